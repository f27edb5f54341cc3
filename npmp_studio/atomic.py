"""Files written whole or not at all.

Every stage writes its outputs (libraries, nominals, checkpoints, cards, JSON reports) into a
temporary file beside the target and renames it over the target only when the write finished,
so a reader never sees half a file and a failed or killed write leaves the old file as it was
(and no temporary behind). The file gets the permissions a plain ``open`` would give it:
``tempfile.mkstemp`` makes owner-only files, and shipped artefacts are read by other users.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np


def _umask() -> int:
    """The process's umask, read without changing it where Linux reports it (setting and
    restoring it would race with other threads creating files, e.g. the app's)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path to write to; it replaces ``path`` when the block ends without error and
    is removed if it raises."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(handle)
    try:
        yield Path(temp)
        os.chmod(temp, 0o666 & ~_umask())
        os.replace(temp, path)
    finally:
        if os.path.exists(temp):
            os.remove(temp)


def write_json(path: str | Path, payload, indent: int | None = 1) -> None:
    with atomic_path(path) as temp:
        temp.write_text(json.dumps(payload, indent=indent))


def save_npz(path: str | Path, compressed: bool = False, **arrays) -> None:
    """``np.savez`` (``np.savez_compressed`` with ``compressed``) to ``path`` as it is named
    (numpy would add ``.npz`` to a name without it)."""
    with atomic_path(path) as temp, open(temp, "wb") as f:
        (np.savez_compressed if compressed else np.savez)(f, **arrays)
