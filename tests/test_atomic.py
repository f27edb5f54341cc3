"""Files are written whole or not at all, readable by others as a plain ``open`` would make them."""

import os
import stat

import numpy as np
import pytest

from npmp_studio.atomic import atomic_path, save_npz, write_json


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "card.json"
    write_json(target, {"steps": 1})
    with pytest.raises(RuntimeError):
        with atomic_path(target) as temp:
            temp.write_text('{"steps": 2, "half')
            raise RuntimeError("killed half way")
    assert target.read_text() == '{\n "steps": 1\n}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["card.json"]


def test_written_files_get_the_permissions_of_a_plain_open(tmp_path):
    previous = os.umask(0o022)
    try:
        write_json(tmp_path / "a.json", [1])
        save_npz(tmp_path / "nominal", compressed=True, states=np.zeros(3))  # no ".npz" added
        (tmp_path / "plain").write_text("x")
    finally:
        os.umask(previous)
    modes = {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()}
    assert modes == {"a.json": 0o644, "nominal": 0o644, "plain": 0o644}  # mkstemp alone gives 0o600
    with np.load(tmp_path / "nominal") as data:
        np.testing.assert_array_equal(data["states"], np.zeros(3))
