"""``npmp-studio import``: reports, exit status, and a library that is never half-written."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import BVH_DIR, DEEPMIMIC_DIR, require_data
from npmp_studio.cli import main


@pytest.fixture(autouse=True)
def _data():
    require_data()


def _bad_files(tmp_path):
    truncated = tmp_path / "truncated.bvh"
    lines = (BVH_DIR / "002_03.bvh").read_text().splitlines()
    truncated.write_text("\n".join(lines[: len(lines) - 20]))
    wrong_bones = tmp_path / "wrong_bones.bvh"
    wrong_bones.write_text((BVH_DIR / "002_03.bvh").read_text().replace("CC_Base_", "Bone_").replace("Thigh", "Xa"))
    nan = tmp_path / "nan.txt"
    nan.write_text((DEEPMIMIC_DIR / "humanoid3d_walk.txt").read_text().replace("0.8475320000", "NaN", 1))
    empty = tmp_path / "empty.bvh"
    empty.write_text("")
    return [truncated, wrong_bones, nan, empty, tmp_path / "missing.bvh"]


def test_bad_files_are_reported_and_the_library_is_left_byte_identical(tmp_path, small_library):
    library = tmp_path / "lib.h5"
    library.write_bytes(small_library.read_bytes())
    before = library.read_bytes()
    report = tmp_path / "report.json"
    status = main(["import", *map(str, _bad_files(tmp_path)), "--out", str(library), "--report", str(report)])
    assert status != 0
    assert library.read_bytes() == before
    errors = json.loads(report.read_text())["errors"]
    assert len(errors) == 5
    by_file = {e["file"].split("/")[-1]: e["error"] for e in errors}
    assert "truncated.bvh" in by_file["truncated.bvh"] and "rows" in by_file["truncated.bvh"]
    assert "CC_Base" not in by_file["wrong_bones.bvh"] and "Bone_" in by_file["wrong_bones.bvh"]
    assert "NaN" in by_file["nan.txt"] or "nan" in by_file["nan.txt"].lower()
    assert "empty" in by_file["empty.bvh"]
    assert "no such file" in by_file["missing.bvh"]
    assert not list(tmp_path.glob("*.tmp"))


def test_good_and_bad_files_together(tmp_path):
    library = tmp_path / "lib.h5"
    report = tmp_path / "report.json"
    good = DEEPMIMIC_DIR / "humanoid3d_jog.txt"
    status = main(["import", str(good), str(tmp_path / "missing.bvh"), "--out", str(library), "--report", str(report)])
    assert status == 1
    payload = json.loads(report.read_text())
    [record] = payload["clips"]
    for key in ("name", "source", "format", "frames", "duration_s", "mean_keypoint_error_cm", "max_keypoint_error_cm",
                "max_foot_penetration_cm", "foot_skate_cm_per_s", "clamped_frames"):
        assert key in record
    assert record["name"] == "deepmimic_jog" and record["format"] == "deepmimic"
    # Appending keeps what is there.
    assert main(["import", str(DEEPMIMIC_DIR / "humanoid3d_run.txt"), "--out", str(library)]) == 0
    from npmp_studio.clips.library import ClipLibrary

    assert ClipLibrary(library).names() == ["deepmimic_jog", "deepmimic_run"]


def test_every_subcommand_has_help():
    for command in ([], ["import"], ["build-library"], ["app"]):
        out = subprocess.run([sys.executable, "-m", "npmp_studio.cli", *command, "--help"], capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        assert "usage" in out.stdout.lower()


def test_bad_cli_arguments_fail_clearly():
    out = subprocess.run([sys.executable, "-m", "npmp_studio.cli", "import", "--no-such-flag"], capture_output=True, text=True)
    assert out.returncode != 0
    assert "no-such-flag" in (out.stdout + out.stderr)


def test_references_refuses_bad_settings_before_any_work(tmp_path, capsys):
    out = tmp_path / "refs.h5"
    assert main(["references", "--floating-support", "2", "--out", str(out), "--work-dir", str(tmp_path / "w")]) == 2
    assert "--floating-support must be a height in metres" in capsys.readouterr().err
    assert main(["references", "--time-scale", "0.5", "--out", str(out), "--work-dir", str(tmp_path / "w")]) == 2
    assert "--time-scale" in capsys.readouterr().err
    assert main(["references", "--smoothed-height-frames", "4", "--out", str(out), "--work-dir", str(tmp_path / "w")]) == 2
    assert "--smoothed-height-frames must be a positive odd number, got 4" in capsys.readouterr().err
    assert main(["references", "--minimax-force", "-5", "--out", str(out), "--work-dir", str(tmp_path / "w")]) == 2
    assert "--minimax-force must be a force in newtons > 0, got -5" in capsys.readouterr().err
    assert main(["references", "--polish-max-miss", "0.5", "--out", str(out), "--work-dir", str(tmp_path / "w")]) == 2
    assert "--polish-max-miss must be a factor of the targets >= 1, got 0.5" in capsys.readouterr().err
    assert not out.exists()


def test_experts_refuses_bad_selection_settings_before_any_work(tmp_path, capsys):
    work = tmp_path / "work"
    assert main(["experts", "--clip", "deepmimic_jog", "--selection-rollouts", "0", "--work-dir", str(work)]) == 2
    assert "--selection-rollouts must be at least 1 and --selection-seed not negative, got 0 and 1000" in capsys.readouterr().err
    assert main(["experts", "--clip", "deepmimic_jog", "--selection-seed", "-1", "--work-dir", str(work)]) == 2
    assert "got 20 and -1" in capsys.readouterr().err
    assert not work.exists()


def test_the_app_refuses_a_bad_optimisation_setting_before_serving():
    from npmp_studio.facade import REPO_ROOT

    out = subprocess.run([sys.executable, str(REPO_ROOT / "app.py"), "--search-rounds", "-1"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode != 0
    assert "app.py: OptimiseConfig: search_rounds must be >= 0, got -1" in out.stderr
    assert "NPMP Studio on" not in out.stdout  # nothing was served


@pytest.mark.parametrize("flag, path, message", [
    ("--model", "/nonexistent/model.pt", "/nonexistent/model.pt: no such model file"),
    ("--library", "/nonexistent/refs.h5", "/nonexistent/refs.h5: no such clip library"),
])
def test_the_app_names_a_missing_model_or_library_before_serving(flag, path, message, capsys):
    from npmp_studio.facade import REPO_ROOT

    out = subprocess.run([sys.executable, str(REPO_ROOT / "app.py"), flag, path], capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and f"app.py: {message}" in out.stderr
    assert "Traceback" not in out.stderr and "NPMP Studio on" not in out.stdout
    assert main(["app", flag, path]) == 2
    assert f"npmp-studio app: {message}" in capsys.readouterr().err
