"""BVH importer: real CMU iClone files from ../shared/data and synthesised CMU-style rigs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from npmp_studio.clips.bvh import looks_like_bvh, parse_bvh, read_bvh
from npmp_studio.clips.keypoints import REQUIRED_KEYPOINTS
from npmp_studio.clips.rig_presets import choose_preset, normalize_bone_name
from npmp_studio.errors import ClipImportError, MalformedFileError, UnmappedRigError
from npmp_studio.facade import find_data_dir

DATA = find_data_dir()
ICLONE = DATA / "cmu_bvh_iclone"

needs_data = pytest.mark.skipif(not ICLONE.is_dir(), reason=f"shared data not found at {ICLONE}")


# --------------------------------------------------------------------------------------------
# Real files


@pytest.fixture(scope="module")
def clip_005_01():
    return read_bvh(ICLONE / "005_01.bvh")


@needs_data
def test_character_creator_preset_units_and_up_axis(clip_005_01):
    clip = clip_005_01
    d = clip.detection
    assert d["rig_preset"] == "character_creator"
    assert d["units"] == "cm"
    assert d["up_axis"] == "+y"
    assert d["mapping"]["pelvis"] == "CC_Base_Hip"
    assert d["mapping"]["left_knee"] == "CC_Base_L_Calf"
    assert d["mapping"]["neck"] == "CC_Base_NeckTwist01"
    assert d["mapping"]["right_wrist"] == "CC_Base_R_Hand"
    assert d["bones_found"] == 100
    assert d["source_fps"] == 60.0 and clip.fps == 60.0
    assert clip.format == "bvh" and clip.name == "005_01"
    assert len(clip.keypoint_names) == 18
    assert clip.num_frames == 299


@needs_data
def test_real_clip_is_metres_z_up(clip_005_01):
    clip = clip_005_01
    legs = []
    for side in ("left", "right"):
        hip, knee, ankle = (clip.keypoint(f"{side}_{j}") for j in ("hip", "knee", "ankle"))
        legs.append(np.linalg.norm(knee - hip, axis=1) + np.linalg.norm(ankle - knee, axis=1))
    leg = float(np.median(legs))
    assert 0.7 < leg < 1.1
    # z up: head above pelvis above ankles in every frame of a walk
    head, pelvis = clip.keypoint("head")[:, 2], clip.keypoint("pelvis")[:, 2]
    ankles = np.minimum(clip.keypoint("left_ankle")[:, 2], clip.keypoint("right_ankle")[:, 2])
    assert np.all(head > pelvis + 0.4) and np.all(pelvis > ankles + 0.7)
    assert 0.8 < np.median(pelvis - ankles) < 1.1


@needs_data
def test_t_pose_detected_and_dropped():
    clip = read_bvh(ICLONE / "007_03.bvh")
    raw = parse_bvh(ICLONE / "007_03.bvh")
    assert clip.detection["t_pose_dropped"] is True
    assert clip.num_frames == raw.num_frames - 1
    # the remaining first frame continues smoothly into the next
    step = np.linalg.norm(clip.keypoints_m[1] - clip.keypoints_m[0], axis=1).max()
    assert step < 0.1


@needs_data
def test_no_t_pose_when_motion_starts_directly(clip_005_01):
    assert clip_005_01.detection["t_pose_dropped"] is False


@needs_data
def test_root_height_lost():
    lost = read_bvh(ICLONE / "002_01.bvh")
    kept = read_bvh(ICLONE / "001_01.bvh")
    assert lost.root_height_lost is True and lost.detection["root_bone"] == "RL_BoneRoot"
    assert lost.detection["rig_preset"] == "character_creator"
    assert lost.detection["units"] == "cm"
    assert kept.root_height_lost is False
    assert kept.detection["pelvis_height_std_m"] > 0.01


@needs_data
def test_every_shared_file_parses():
    files = sorted(ICLONE.glob("*.bvh"))
    assert len(files) >= 50
    for path in files:
        assert looks_like_bvh(path)
        clip = read_bvh(path)
        d = clip.detection
        assert d["rig_preset"] == "character_creator", path
        assert d["units"] == "cm" and d["up_axis"] == "+y", path
        assert 0.7 < d["leg_length_m"] < 1.1, path
        assert d["root_height_lost"] == (path.stem in {"002_01", "002_03", "007_01"}), path
        assert clip.fps == 60.0


# --------------------------------------------------------------------------------------------
# Synthesised CMU-style rig

# z-up rest pose (T-pose), y = forward, -x = the body's left (right-handed body); inches.
_CMU_RIG = [
    # name, parent, offset
    ("Hips", None, (0, 0, 0)),
    ("LHipJoint", "Hips", (0, 0, 0)),
    ("LeftUpLeg", "LHipJoint", (-3.5, 0, -3.0)),
    ("LeftLeg", "LeftUpLeg", (0, 0, -17.5)),
    ("LeftFoot", "LeftLeg", (0, 0, -17.0)),
    ("LeftToeBase", "LeftFoot", (0, 5.5, -2.5)),
    ("RHipJoint", "Hips", (0, 0, 0)),
    ("RightUpLeg", "RHipJoint", (3.5, 0, -3.0)),
    ("RightLeg", "RightUpLeg", (0, 0, -17.5)),
    ("RightFoot", "RightLeg", (0, 0, -17.0)),
    ("RightToeBase", "RightFoot", (0, 5.5, -2.5)),
    ("LowerBack", "Hips", (0, 0, 0)),
    ("Spine", "LowerBack", (0, 0, 5.0)),
    ("Spine1", "Spine", (0, 0, 5.5)),
    ("Neck", "Spine1", (0, 0, 5.5)),
    ("Neck1", "Neck", (0, 0, 4.0)),
    ("Head", "Neck1", (0, 0, 5.0)),
    ("LeftShoulder", "Spine1", (0, 0, 5.5)),
    ("LeftArm", "LeftShoulder", (-7.0, 0, 1.0)),
    ("LeftForeArm", "LeftArm", (-11.0, 0, 0)),
    ("LeftHand", "LeftForeArm", (-9.5, 0, 0)),
    ("RightShoulder", "Spine1", (0, 0, 5.5)),
    ("RightArm", "RightShoulder", (7.0, 0, 1.0)),
    ("RightForeArm", "RightArm", (11.0, 0, 0)),
    ("RightHand", "RightForeArm", (9.5, 0, 0)),
]
_ROOT_HEIGHT_IN = 38.0


def _frame_values(t: int, names: list[str]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(position xyz, rotation xyz in degrees) per joint, z-up; t = 0 is the T-pose."""
    out = {n: (np.zeros(3), np.zeros(3)) for n in names}
    if t == 0:
        out["Hips"] = (np.array([0.0, 0.0, _ROOT_HEIGHT_IN]), np.zeros(3))
        return out
    phase = 0.25 * t
    out["Hips"] = (
        np.array([0.2 * np.sin(phase), 1.2 * t, _ROOT_HEIGHT_IN - 1.5 + np.sin(2 * phase)]),
        np.array([2.0 * np.sin(phase), 0.0, 5.0 * np.sin(phase)]),
    )
    out["LeftUpLeg"] = (np.zeros(3), np.array([25.0 * np.sin(phase), 0.0, 0.0]))
    out["RightUpLeg"] = (np.zeros(3), np.array([-25.0 * np.sin(phase), 0.0, 0.0]))
    out["LeftLeg"] = (np.zeros(3), np.array([-20.0 - 15.0 * np.sin(phase), 0.0, 0.0]))
    out["RightLeg"] = (np.zeros(3), np.array([-20.0 + 15.0 * np.sin(phase), 0.0, 0.0]))
    out["LeftArm"] = (np.zeros(3), np.array([10.0 * np.sin(phase), -75.0, 0.0]))  # arm down
    out["RightArm"] = (np.zeros(3), np.array([-10.0 * np.sin(phase), 75.0, 0.0]))
    out["LeftForeArm"] = (np.zeros(3), np.array([0.0, 0.0, 20.0]))
    out["RightForeArm"] = (np.zeros(3), np.array([0.0, 0.0, -20.0]))
    return out


def write_cmu_bvh(
    path: Path,
    *,
    up: str = "z",
    scale: float = 1.0,
    frames: int = 40,
    t_pose: bool = True,
    rename: dict[str, str] | None = None,
) -> Path:
    """Write a CMU-conversion-style BVH. ``up="y"`` writes the same motion rotated to y up
    (file = (x, z, -y) of the z-up motion); ``scale`` multiplies the inch lengths."""
    perm, sgn = ((0, 1, 2), (1, 1, 1)) if up == "z" else ((0, 2, 1), (1, -1, 1))
    axis = "XYZ"
    rename = rename or {}
    names = [n for n, _, _ in _CMU_RIG]
    children: dict[str | None, list[str]] = {}
    offsets = {}
    for name, parent, offset in _CMU_RIG:
        children.setdefault(parent, []).append(name)
        offsets[name] = np.asarray(offset, float)

    def to_file(vec: np.ndarray) -> np.ndarray:
        out = np.zeros(3)
        for a in range(3):
            out[perm[a]] = sgn[a] * vec[a]
        return out

    # rotation channel order per joint (z-up axes), mapped to file axes
    root_rot_order = (2, 0, 1)  # Zrotation Xrotation Yrotation
    joint_rot_order = (2, 1, 0)  # Zrotation Yrotation Xrotation
    lines = ["HIERARCHY"]

    def emit(name: str, depth: int) -> None:
        pad = "  " * depth
        kw = "ROOT" if depth == 0 else "JOINT"
        lines.append(f"{pad}{kw} {rename.get(name, name)}")
        lines.append(pad + "{")
        off = to_file(offsets[name]) * scale
        lines.append(f"{pad}  OFFSET {off[0]:.6f} {off[1]:.6f} {off[2]:.6f}")
        if depth == 0:
            chans = [f"{axis[perm[a]]}position" for a in range(3)]
            chans += [f"{axis[perm[a]]}rotation" for a in root_rot_order]
        else:
            chans = [f"{axis[perm[a]]}rotation" for a in joint_rot_order]
        lines.append(f"{pad}  CHANNELS {len(chans)} {' '.join(chans)}")
        kids = children.get(name, [])
        for kid in kids:
            emit(kid, depth + 1)
        if not kids:
            lines.extend([f"{pad}  End Site", pad + "  {", f"{pad}    OFFSET 0 0 0", pad + "  }"])
        lines.append(pad + "}")

    emit("Hips", 0)
    order = []  # file order of joints (DFS)

    def dfs(name: str) -> None:
        order.append(name)
        for kid in children.get(name, []):
            dfs(kid)

    dfs("Hips")
    rows = []
    for t in range(0 if t_pose else 1, frames + 1):
        values = _frame_values(t, names)
        row = []
        for name in order:
            pos, rot = values[name]
            if name == "Hips":
                row += [sgn[a] * pos[a] * scale for a in range(3)]  # channel order
                row += [sgn[a] * rot[a] for a in root_rot_order]
            else:
                row += [sgn[a] * rot[a] for a in joint_rot_order]
        rows.append(" ".join(f"{v:.6f}" for v in row))
    lines += ["MOTION", f"Frames: {len(rows)}", "Frame Time: 0.008333", *rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_synthesised_cmu_inches_z_up(tmp_path):
    clip = read_bvh(write_cmu_bvh(tmp_path / "walk.bvh"))
    d = clip.detection
    assert d["rig_preset"] == "cmu_bvh"
    assert d["units"] == "in"
    assert d["up_axis"] == "+z"
    assert d["t_pose_dropped"] is True and clip.num_frames == 40
    assert clip.fps == 120.0
    assert clip.root_height_lost is False
    m = d["mapping"]
    assert m["left_hip"] == "LeftUpLeg" and m["left_shoulder"] == "LeftArm"
    assert m["chest"] == "Spine1" and m["neck"] == "Neck" and m["left_wrist"] == "LeftHand"
    assert abs(d["leg_length_m"] - 34.5 * 0.0254) < 1e-6
    # frame 1 of the file (first kept): pelvis at the written root position, in metres
    assert np.allclose(clip.keypoint("pelvis")[0], np.array([0.2 * np.sin(0.25), 1.2, 36.5 + np.sin(0.5)]) * 0.0254, atol=1e-6)


def _handedness(clip) -> float:
    """Mean of (forward x left) . up over the clip: > 0 for an unmirrored body, z up."""
    forward = np.gradient(clip.keypoint("pelvis"), axis=0)
    left = clip.keypoint("left_hip") - clip.keypoint("right_hip")
    return float(np.mean(np.cross(forward, left)[:, 2]))


@needs_data
def test_real_walk_is_not_mirrored(clip_005_01):
    assert _handedness(clip_005_01) > 0


def test_synthesised_is_not_mirrored(tmp_path):
    assert _handedness(read_bvh(write_cmu_bvh(tmp_path / "z.bvh"))) > 0
    assert _handedness(read_bvh(write_cmu_bvh(tmp_path / "y.bvh", up="y"))) > 0


def test_position_channels_replacing_offset(tmp_path):
    """Rigs whose root channels are absolute (OFFSET = rest position) read the same."""
    base = write_cmu_bvh(tmp_path / "base.bvh")
    text = base.read_text().replace("  OFFSET 0.000000 0.000000 0.000000", f"  OFFSET 0 0 {_ROOT_HEIGHT_IN}", 1)
    (tmp_path / "abs.bvh").write_text(text)
    absolute = read_bvh(tmp_path / "abs.bvh")
    assert absolute.detection["position_channels"] == "replace_offset"
    assert np.allclose(absolute.keypoints_m, read_bvh(base).keypoints_m)


def test_synthesised_y_up_metres_matches_z_up_inches(tmp_path):
    z_in = read_bvh(write_cmu_bvh(tmp_path / "z.bvh"))
    y_m = read_bvh(write_cmu_bvh(tmp_path / "y.bvh", up="y", scale=0.0254))
    assert y_m.detection["up_axis"] == "+y"
    assert y_m.detection["units"] == "m"
    assert y_m.detection["rig_preset"] == "cmu_bvh"
    assert y_m.keypoint_names == z_in.keypoint_names
    assert np.allclose(y_m.keypoints_m, z_in.keypoints_m, atol=1e-5)


def test_synthesised_centimetres_without_t_pose(tmp_path):
    clip = read_bvh(write_cmu_bvh(tmp_path / "cm.bvh", scale=2.54, t_pose=False))
    assert clip.detection["units"] == "cm"
    assert clip.detection["t_pose_dropped"] is False
    assert clip.num_frames == 40


def test_mixamo_prefix_and_shoulder_rule(tmp_path):
    mix = {n: f"mixamorig:{n}" for n, _, _ in _CMU_RIG}
    clip = read_bvh(write_cmu_bvh(tmp_path / "mix.bvh", rename=mix))
    assert clip.detection["mapping"]["left_shoulder"] == "mixamorig:LeftArm"
    assert clip.detection["rig_preset"] in ("cmu_bvh", "mixamo")
    # A Mixamo rig (Spine2) uses Spine2 as the chest.
    names = ["mixamorig:Hips", "mixamorig:Spine", "mixamorig:Spine1", "mixamorig:Spine2",
             "mixamorig:Neck", "mixamorig:Head", "mixamorig:LeftUpLeg", "mixamorig:LeftLeg",
             "mixamorig:LeftFoot", "mixamorig:RightUpLeg", "mixamorig:RightLeg",
             "mixamorig:RightFoot", "mixamorig:LeftShoulder", "mixamorig:LeftArm"]
    preset, mapping = choose_preset(names)
    assert preset == "mixamo" and mapping["chest"] == "mixamorig:Spine2"
    assert mapping["left_shoulder"] == "mixamorig:LeftArm"
    # Without LeftArm, LeftShoulder is the shoulder joint.
    names = ["Hips", "LeftHip", "LeftKnee", "LeftAnkle", "RightHip", "RightKnee", "RightAnkle",
             "Chest", "Neck", "Head", "LeftShoulder", "LeftElbow", "LeftWrist"]
    preset, mapping = choose_preset(names)
    assert preset is not None and mapping["left_shoulder"] == "LeftShoulder"
    assert mapping["left_elbow"] == "LeftElbow" and mapping["left_hip"] == "LeftHip"
    assert normalize_bone_name("Bip01 L Thigh") == "lthigh"


def test_unknown_bones_raise_unmapped_rig_error_then_mapping_works(tmp_path):
    rename = {n: f"Bone{i:02d}" for i, (n, _, _) in enumerate(_CMU_RIG)}
    path = write_cmu_bvh(tmp_path / "odd.bvh", rename=rename)
    with pytest.raises(UnmappedRigError) as info:
        read_bvh(path)
    message = str(info.value)
    assert str(path) in message
    assert "Bone00" in message and "Bone24" in message
    assert "mapping=" in message and "--bone-map" in message
    mapping = {
        "pelvis": rename["Hips"],
        "left_hip": rename["LeftUpLeg"], "left_knee": rename["LeftLeg"],
        "left_ankle": rename["LeftFoot"], "right_hip": rename["RightUpLeg"],
        "right_knee": rename["RightLeg"], "right_ankle": rename["RightFoot"],
        "head": rename["Head"],
    }
    clip = read_bvh(path, mapping=json.loads(json.dumps(mapping)))
    assert clip.detection["rig_preset"] == "custom"
    assert set(clip.keypoint_names) == set(REQUIRED_KEYPOINTS) | {"head"}
    assert clip.detection["units"] == "in" and clip.detection["up_axis"] == "+z"
    with pytest.raises(UnmappedRigError, match="NoSuchBone"):
        read_bvh(path, mapping={**mapping, "head": "NoSuchBone"})


def test_joint_with_six_channels_and_extra_root(tmp_path):
    """A root above the hips and 6 channels on a non-root joint parse and map."""
    text = write_cmu_bvh(tmp_path / "base.bvh").read_text().splitlines()
    out = ["HIERARCHY", "ROOT SceneRoot", "{", "  OFFSET 0 0 0",
           "  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation"]
    body = text[1:text.index("MOTION")]
    body[0] = body[0].replace("ROOT", "JOINT")
    out += body + ["}"]
    rows = text[text.index("MOTION") + 3:]
    out += text[text.index("MOTION"):text.index("MOTION") + 3]
    out += ["0 0 0 0 0 0 " + r for r in rows]
    path = tmp_path / "rooted.bvh"
    path.write_text("\n".join(out) + "\n")
    clip = read_bvh(path)
    base = read_bvh(tmp_path / "base.bvh")
    assert clip.detection["root_bone"] == "SceneRoot"
    assert np.allclose(clip.keypoints_m, base.keypoints_m, atol=1e-6)


# --------------------------------------------------------------------------------------------
# Errors


def test_missing_and_empty_files(tmp_path):
    missing = tmp_path / "nope.bvh"
    with pytest.raises(ClipImportError, match="nope.bvh.*not found"):
        read_bvh(missing)
    empty = tmp_path / "empty.bvh"
    empty.write_text("  \n\n")
    with pytest.raises(MalformedFileError, match="empty.bvh.*empty"):
        read_bvh(empty)
    assert not looks_like_bvh(empty) and not looks_like_bvh(missing)
    other = tmp_path / "other.bvh"
    other.write_text('{"Frames": []}')
    with pytest.raises(MalformedFileError, match="HIERARCHY"):
        read_bvh(other)


def test_truncated_motion(tmp_path):
    good = write_cmu_bvh(tmp_path / "good.bvh")
    lines = good.read_text().splitlines()
    short = tmp_path / "short.bvh"
    short.write_text("\n".join(lines[:-5]) + "\n")  # 5 rows missing
    with pytest.raises(MalformedFileError, match=r"short.bvh.*truncated.*Frames: 41.*only 36 rows"):
        read_bvh(short)
    cut = tmp_path / "cut.bvh"
    cut.write_text("\n".join(lines[:-1]) + "\n" + lines[-1][: len(lines[-1]) // 2])
    with pytest.raises(MalformedFileError, match=r"cut.bvh.*frame 40.*expected 78 values.*found"):
        read_bvh(cut)
    hier = tmp_path / "hier.bvh"
    hier.write_text("\n".join(lines[:20]))
    with pytest.raises(MalformedFileError, match="hier.bvh.*MOTION"):
        read_bvh(hier)


def test_bad_values(tmp_path):
    lines = write_cmu_bvh(tmp_path / "good.bvh").read_text().splitlines()
    start = lines.index("MOTION") + 3
    nan = list(lines)
    row = nan[start + 3].split()
    row[7] = "nan"
    nan[start + 3] = " ".join(row)
    (tmp_path / "nan.bvh").write_text("\n".join(nan))
    with pytest.raises(MalformedFileError, match=r"nan.bvh.*frame 3.*NaN or inf"):
        read_bvh(tmp_path / "nan.bvh")
    word = list(lines)
    word[start + 2] = word[start + 2].replace(word[start + 2].split()[4], "abc", 1)
    (tmp_path / "word.bvh").write_text("\n".join(word))
    with pytest.raises(MalformedFileError, match=r"word.bvh.*frame 2.*non-numeric value 'abc'"):
        read_bvh(tmp_path / "word.bvh")
    zero = list(lines[:start])
    zero[start - 2] = "Frames: 0"
    (tmp_path / "zero.bvh").write_text("\n".join(zero))
    with pytest.raises(MalformedFileError, match="zero.bvh.*Frames: 0"):
        read_bvh(tmp_path / "zero.bvh")
    dt = list(lines)
    dt[start - 1] = "Frame Time: 0"
    (tmp_path / "dt.bvh").write_text("\n".join(dt))
    with pytest.raises(MalformedFileError, match="dt.bvh.*Frame Time must be positive"):
        read_bvh(tmp_path / "dt.bvh")


@needs_data
def test_truncated_real_file(tmp_path):
    text = (ICLONE / "002_03.bvh").read_text()
    bad = tmp_path / "002_03.bvh"
    bad.write_text(text[: len(text) - 5000])
    with pytest.raises(MalformedFileError, match=r"002_03.bvh.*truncated"):
        read_bvh(bad)
