"""Tests of the DeepMimic importer on the real shared motion files."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from npmp_studio.clips.deepmimic import Y_UP_TO_Z_UP, looks_like_deepmimic, read_deepmimic
from npmp_studio.clips.keypoints import KEYPOINT_NAMES, REQUIRED_KEYPOINTS
from npmp_studio.errors import ClipImportError, MalformedFileError
from npmp_studio.facade import find_data_dir

DATA = find_data_dir() / "deepmimic"
WALK = DATA / "humanoid3d_walk.txt"
CHARACTER = DATA / "humanoid3d_character.txt"
MOTIONS = sorted(p for p in DATA.glob("humanoid3d_*.txt") if p != CHARACTER)

pytestmark = pytest.mark.skipif(not WALK.is_file(), reason=f"no DeepMimic data at {DATA}")


@pytest.fixture(scope="module")
def walk():
    return read_deepmimic(WALK)


def _forward_and_up(motion):
    """Per-frame unit heading (from the hips) and the world up axis."""
    left = motion.keypoint("left_hip") - motion.keypoint("right_hip")
    left[:, 2] = 0.0
    left /= np.linalg.norm(left, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    return np.cross(left, up), up


def _offset_from_line(point, start, end):
    """Component of ``point - start`` perpendicular to the line start -> end, per frame."""
    axis = end - start
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    rel = point - start
    return rel - np.sum(rel * axis, axis=1, keepdims=True) * axis


def test_conversion_is_a_proper_rotation():
    assert np.linalg.det(Y_UP_TO_Z_UP) == pytest.approx(1.0)
    np.testing.assert_allclose(Y_UP_TO_Z_UP @ np.array([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0])


def test_walk_plausible(walk):
    assert walk.name == "walk"
    assert walk.format == "deepmimic"
    assert walk.fps == pytest.approx(30.0, rel=1e-3)
    assert walk.num_frames == 39
    assert set(REQUIRED_KEYPOINTS) <= set(walk.keypoint_names)
    assert set(walk.keypoint_names) == set(KEYPOINT_NAMES)
    assert not walk.root_height_lost
    det = walk.detection
    assert det["units"] == "m" and det["up_axis"] == "+y" and det["t_pose_dropped"] is False
    assert det["loop"] == "wrap" and det["rig_preset"] == "deepmimic_humanoid3d"
    assert det["source_fps"] == pytest.approx(30.0, rel=1e-3)
    assert det["resampled"] is False

    pelvis = walk.keypoint("pelvis")
    for side in ("left", "right"):
        leg = np.linalg.norm(walk.keypoint(f"{side}_ankle") - pelvis, axis=1)
        assert 0.75 < leg.max() < 1.0
        ankle_z = walk.keypoint(f"{side}_ankle")[:, 2]
        assert 0.0 < ankle_z.min() < 0.12  # feet reach the floor
        toe_z = walk.keypoint(f"{side}_toe")[:, 2]
        assert -0.02 < toe_z.min() < 0.08
    # z up: pelvis ~0.85 m high, head well above it, every keypoint above ground-ish
    assert 0.75 < pelvis[:, 2].mean() < 0.95
    assert np.all(walk.keypoint("head")[:, 2] > pelvis[:, 2] + 0.4)
    assert np.all(walk.keypoint("chest")[:, 2] > pelvis[:, 2])
    assert np.all(walk.keypoint("neck")[:, 2] > walk.keypoint("chest")[:, 2])
    assert walk.keypoints_m[:, :, 2].min() > -0.05
    # left is +y (right-handed, x forward): left hip on the left of the walking direction
    travel = pelvis[-1] - pelvis[0]
    assert np.linalg.norm(travel[:2]) > 1.0 and abs(travel[2]) < 0.05
    forward, _ = _forward_and_up(walk)
    assert np.mean(forward @ (travel / np.linalg.norm(travel))) > 0.9
    # rigid bones keep their lengths
    thigh = np.linalg.norm(walk.keypoint("left_knee") - walk.keypoint("left_hip"), axis=1)
    np.testing.assert_allclose(thigh, 0.421546, atol=1e-6)


def test_knees_bend_backwards_and_elbows_forwards(walk):
    forward, _ = _forward_and_up(walk)
    for side in ("left", "right"):
        knee = _offset_from_line(
            walk.keypoint(f"{side}_knee"), walk.keypoint(f"{side}_hip"),
            walk.keypoint(f"{side}_ankle"),
        )
        along = np.sum(knee * forward, axis=1)
        assert np.all(along > -0.005), along.min()  # knee in front of the hip-ankle line
        assert along.mean() > 0.02
        wrist = _offset_from_line(
            walk.keypoint(f"{side}_wrist"), walk.keypoint(f"{side}_shoulder"),
            walk.keypoint(f"{side}_elbow"),
        )
        # forearm flexes forwards: the wrist leaves the upper-arm line towards the front
        assert np.mean(np.sum(wrist * forward, axis=1)) > 0.02


def test_embedded_skeleton_matches_character_file(walk, tmp_path):
    copy = tmp_path / "humanoid3d_walk.txt"
    shutil.copy(WALK, copy)
    embedded = read_deepmimic(copy)
    assert embedded.detection["character"] == "embedded"
    assert embedded.keypoint_names == walk.keypoint_names
    np.testing.assert_allclose(embedded.keypoints_m, walk.keypoints_m, atol=2e-3)
    explicit = read_deepmimic(copy, character_path=CHARACTER)
    np.testing.assert_allclose(explicit.keypoints_m, walk.keypoints_m, atol=1e-12)


@pytest.mark.parametrize("path", MOTIONS, ids=lambda p: p.stem)
def test_every_motion_parses(path):
    assert looks_like_deepmimic(path)
    motion = read_deepmimic(path)
    assert motion.name == path.stem.removeprefix("humanoid3d_")
    assert motion.num_frames >= 2 and 10.0 < motion.fps < 150.0
    assert np.all(np.isfinite(motion.keypoints_m))
    assert motion.detection["loop"] in ("wrap", "none")
    # a rigid skeleton: bone lengths stay those of humanoid3d in every frame (up to resampling)
    for a, b, length in [("left_hip", "left_knee", 0.421546), ("right_knee", "right_ankle", 0.40987),
                         ("left_elbow", "left_wrist", 0.258947)]:
        bone = np.linalg.norm(motion.keypoint(b) - motion.keypoint(a), axis=1)
        np.testing.assert_allclose(bone, length, atol=0.02)
    extent = motion.keypoints_m[:, :, 2].max(axis=1) - motion.keypoints_m[:, :, 2].min(axis=1)
    assert 0.1 < extent.min() and extent.max() < 2.0
    assert motion.keypoints_m[:, :, 2].min() > -0.15  # roughly on the floor, z up
    assert motion.keypoint("pelvis")[:, 2].max() > 0.25


def test_irregular_durations_are_resampled():
    roll = read_deepmimic(DATA / "humanoid3d_roll.txt")
    assert roll.detection["resampled"] is True
    assert "median" in roll.detection["resample_note"]
    frames = json.loads((DATA / "humanoid3d_roll.txt").read_text())["Frames"]
    total = sum(f[0] for f in frames[:-1])
    assert (roll.num_frames - 1) / roll.fps == pytest.approx(total, abs=1.0 / roll.fps)


def test_sniff():
    assert not looks_like_deepmimic(CHARACTER)
    assert not looks_like_deepmimic(DATA / "missing.txt")
    assert not looks_like_deepmimic(DATA / "LICENSE")


# ---------------------------------------------------------------------------------------------
# Bad inputs


def _walk_data():
    return json.loads(WALK.read_text())


def _write(tmp_path, text, name="humanoid3d_bad.txt"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_truncated_row(tmp_path):
    data = _walk_data()
    data["Frames"][5] = data["Frames"][5][:-1]
    path = _write(tmp_path, json.dumps(data))
    with pytest.raises(MalformedFileError) as err:
        read_deepmimic(path)
    message = str(err.value)
    assert str(path) in message and "frame 5" in message and "43" in message and "44" in message


def test_truncated_file(tmp_path):
    path = _write(tmp_path, WALK.read_text()[:5000])
    with pytest.raises(MalformedFileError, match="invalid JSON") as err:
        read_deepmimic(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("value", ["NaN", "Infinity"])
def test_nan_or_inf(tmp_path, value):
    data = _walk_data()
    data["Frames"][3][10] = 12345.5
    text = json.dumps(data).replace("12345.5", value)
    path = _write(tmp_path, text)
    with pytest.raises(MalformedFileError, match="NaN or inf") as err:
        read_deepmimic(path)
    assert str(path) in str(err.value) and "frame 3" in str(err.value)


def test_zero_quaternion(tmp_path):
    data = _walk_data()
    data["Frames"][2][8:12] = [0, 0, 0, 0]
    path = _write(tmp_path, json.dumps(data))
    with pytest.raises(MalformedFileError, match="chest quaternion has zero length"):
        read_deepmimic(path)


def test_unnormalised_quaternions_are_normalised(tmp_path, walk):
    data = _walk_data()
    for frame in data["Frames"]:
        frame[4:8] = [2.0 * v for v in frame[4:8]]
    motion = read_deepmimic(_write(tmp_path, json.dumps(data)), character_path=CHARACTER)
    np.testing.assert_allclose(motion.keypoints_m, walk.keypoints_m, atol=1e-9)


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty"),
        ("   \n", "empty"),
        ("{not json", "invalid JSON"),
        ("[1, 2]", "JSON object"),
        ('{"Loop": "wrap"}', '"Frames"'),
        ('{"Loop": "wrap", "Frames": []}', "empty"),
        ('{"Frames": "abc"}', "must be a list"),
    ],
)
def test_bad_files(tmp_path, text, match):
    path = _write(tmp_path, text)
    with pytest.raises(MalformedFileError, match=match) as err:
        read_deepmimic(path)
    assert str(path) in str(err.value)


def test_one_frame(tmp_path):
    data = _walk_data()
    data["Frames"] = data["Frames"][:1]
    with pytest.raises(MalformedFileError, match="at least 2 frames"):
        read_deepmimic(_write(tmp_path, json.dumps(data)))


def test_missing_file(tmp_path):
    path = tmp_path / "humanoid3d_nothing.txt"
    with pytest.raises(ClipImportError, match="no such file") as err:
        read_deepmimic(path)
    assert str(path) in str(err.value)


def test_character_file_as_motion():
    with pytest.raises(MalformedFileError, match="character file"):
        read_deepmimic(CHARACTER)


def test_missing_explicit_character(tmp_path):
    missing = tmp_path / "nope_character.txt"
    with pytest.raises(ClipImportError, match="no such file") as err:
        read_deepmimic(WALK, character_path=missing)
    assert str(missing) in str(err.value)
