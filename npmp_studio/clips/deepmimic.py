"""Importer for DeepMimic motion files (``humanoid3d_*.txt``) as canonical keypoints.

A DeepMimic motion is a JSON object ``{"Loop": "wrap" | "none", "Frames": [[...], ...]}``. Each
frame row is ``[duration, root pos xyz, root quat wxyz, then one entry per joint in joint-ID
order]``: a spherical joint gives its local rotation as a quaternion wxyz (4 numbers), a revolute
joint one angle in radians (1 number), a fixed joint nothing. The skeleton (joint names, parents,
types and ``Attach`` offsets) comes from the character file, ``humanoid3d_character.txt``, which by
default is looked up next to the motion file; when it is absent an embedded copy of the
humanoid3d joint tree is used (``detection["character"] == "embedded"``).

Conventions established here
----------------------------
* DeepMimic frames are y up, metres, right-handed, with x forward and z to the character's right
  (``right_hip`` sits at +z, the foot box extends along +x). World positions are turned z up by the
  proper rotation ``(x, y, z) -> (x, -z, y)`` (det +1, checked at import), so the output is x
  forward, y left, z up, like MuJoCo's humanoids.
* A revolute joint (knees, elbows) rotates about its local z axis (the lateral axis). With
  DeepMimic's limits (knee in [-pi, 0], elbow in [0, pi]) this bends knees backwards and elbows
  forwards; the tests check it on the walk.
* Forward kinematics: ``R_j = R_parent @ R_local_j`` and ``p_j = p_parent + R_parent @ attach_j``;
  the root's position and orientation are the world values in the row. Non-zero ``AttachTheta``
  values are not supported (the humanoid3d skeleton has none) and are refused.
* Timing: ``fps = 1 / median(duration)`` over every frame but the last (whose duration is usually 0
  and never used). When the durations are not constant (within 0.1 %), the keypoint positions are
  resampled by linear interpolation onto a regular grid at the median duration and
  ``detection["resampled"]`` says so (``humanoid3d_roll`` has one doubled frame).

Keypoint mapping (DeepMimic joint -> canonical keypoint -> CMU humanoid body)
-----------------------------------------------------------------------------
Compared, the DeepMimic joint centres sit (above the root, rest pose) at chest 0.236 m, neck
0.460 m, shoulders 0.480 m; the CMU humanoid's at thorax 0.272, lowerneck 0.409, upperneck and
shoulders 0.517, head 0.673 m. Scaled by the pelvis-to-shoulder height the CMU thorax falls at
0.252 m, close to the DeepMimic chest joint, but the DeepMimic neck joint lies at shoulder level,
where the CMU *upper* neck is, 8 cm above the base of the neck (``lowerneck``). Hence:

* ``pelvis`` = root; hips, knees, ankles, shoulders, elbows and wrists = the joints of those names
  (the wrists are fixed joints: their centres are still well defined).
* ``chest`` = the ``chest`` joint.
* ``neck`` (base of the neck, CMU ``lowerneck``) is synthesised as a point fixed in the chest
  frame, on the midline at 56 % of the chest-joint-to-shoulder height (0.136 m above the chest
  joint), the same fraction as the CMU lowerneck between thorax and shoulders. Both it and the
  shoulders hang off the rigid upper body in either rig, so this is a rigid-for-rigid match; the
  DeepMimic neck joint itself is not output (it corresponds to no keypoint).
* ``head`` (base of skull, CMU ``head`` origin) is synthesised in the neck joint's frame (which
  plays the CMU upperneck's role) at half a head radius below the centre of the head sphere of the
  neck body (``BodyDefs`` "neck": centre 0.175 m above the joint, diameter 0.205 m -> 0.124 m),
  as the CMU head origin sits about half its head capsule's radius below the capsule's centre.
* ``left_toe`` / ``right_toe`` (CMU ``ltoes``/``rtoes``, the ball of the foot) are synthesised in
  the ankle frame from the foot box of ``BodyDefs``: 75 % of the box length from the heel, a quarter
  of the box height above the sole, on the foot's midline. For humanoid3d this is (0.089, -0.036,
  0) m in the ankle frame (x forward, y up); the same numbers are used when the character file has
  no foot boxes.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from npmp_studio.clips.keypoints import KEYPOINT_NAMES
from npmp_studio.clips.source import SourceMotion
from npmp_studio.errors import ClipImportError, MalformedFileError

__all__ = ["read_deepmimic", "looks_like_deepmimic", "Y_UP_TO_Z_UP"]

Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""Maps DeepMimic's y-up vectors to z up: (x, y, z) -> (x, -z, y); a proper rotation."""
assert abs(np.linalg.det(Y_UP_TO_Z_UP) - 1.0) < 1e-12
assert np.allclose(Y_UP_TO_Z_UP @ Y_UP_TO_Z_UP.T, np.eye(3))

_CHARACTER_FILE = "humanoid3d_character.txt"
_NAME_PREFIX = "humanoid3d_"
_DURATION_TOLERANCE = 1e-3
"""Relative spread of frame durations still treated as constant."""

_DOFS = {"none": 0, "spherical": 4, "revolute": 1, "fixed": 0}

# Joint tree of DeepMimic's humanoid3d character (humanoid3d_character.txt, "Skeleton"/"Joints"):
# (ID, name, type, parent ID, AttachX, AttachY, AttachZ). Copied numbers from DeepMimic,
# Copyright (c) 2018 Xue Bin Peng, MIT licensed (see /work/shared/data/deepmimic/LICENSE).
_EMBEDDED_JOINTS: tuple[tuple[int, str, str, int, float, float, float], ...] = (
    (0, "root", "none", -1, 0.0, 0.0, 0.0),
    (1, "chest", "spherical", 0, 0.0, 0.236151, 0.0),
    (2, "neck", "spherical", 1, 0.0, 0.223894, 0.0),
    (3, "right_hip", "spherical", 0, 0.0, 0.0, 0.084887),
    (4, "right_knee", "revolute", 3, 0.0, -0.421546, 0.0),
    (5, "right_ankle", "spherical", 4, 0.0, -0.409870, 0.0),
    (6, "right_shoulder", "spherical", 1, -0.02405, 0.24350, 0.18311),
    (7, "right_elbow", "revolute", 6, 0.0, -0.274788, 0.0),
    (8, "right_wrist", "fixed", 7, 0.0, -0.258947, 0.0),
    (9, "left_hip", "spherical", 0, 0.0, 0.0, -0.084887),
    (10, "left_knee", "revolute", 9, 0.0, -0.421546, 0.0),
    (11, "left_ankle", "spherical", 10, 0.0, -0.409870, 0.0),
    (12, "left_shoulder", "spherical", 1, -0.02405, 0.24350, -0.18311),
    (13, "left_elbow", "revolute", 12, 0.0, -0.274788, 0.0),
    (14, "left_wrist", "fixed", 13, 0.0, -0.258947, 0.0),
)
# Ball of the foot in the ankle frame and base of skull in the neck frame, derived (see the module
# docstring) from humanoid3d's BodyDefs; used when a character file lacks those bodies.
_DEFAULT_TOE_OFFSET = (0.089, -0.036, 0.0)
_DEFAULT_HEAD_OFFSET = (0.0, 0.124, 0.0)
_NECK_FRACTION = 0.56
"""CMU humanoid: (lowerneck - thorax) / (shoulder - thorax) height, 0.137 / 0.245."""

_JOINT_KEYPOINTS = {
    "pelvis": "root",
    "chest": "chest",
    "left_hip": "left_hip",
    "left_knee": "left_knee",
    "left_ankle": "left_ankle",
    "right_hip": "right_hip",
    "right_knee": "right_knee",
    "right_ankle": "right_ankle",
    "left_shoulder": "left_shoulder",
    "left_elbow": "left_elbow",
    "left_wrist": "left_wrist",
    "right_shoulder": "right_shoulder",
    "right_elbow": "right_elbow",
    "right_wrist": "right_wrist",
}
"""Keypoints that are DeepMimic joint centres."""

_NEEDED_JOINTS = ("root", "left_hip", "left_knee", "left_ankle", "right_hip", "right_knee",
                  "right_ankle")


@dataclass(frozen=True)
class _Joint:
    id: int
    name: str
    type: str
    parent: int
    attach: np.ndarray  # (3,), parent frame, y up


@dataclass(frozen=True)
class _Character:
    joints: tuple[_Joint, ...]  # sorted by ID, parents before children
    source: str  # path of the character file or "embedded"
    toe_offset: dict[str, np.ndarray]  # ankle joint name -> point in its frame
    head_offset: np.ndarray | None  # in the neck frame

    @property
    def row_length(self) -> int:
        return 1 + 3 + 4 + sum(_DOFS[j.type] for j in self.joints[1:])

    def index(self, name: str) -> int | None:
        for i, joint in enumerate(self.joints):
            if joint.name == name:
                return i
        return None


# --------------------------------------------------------------------------------------------
# Public API


def looks_like_deepmimic(path: str | Path) -> bool:
    """Cheap sniff: the file starts like a JSON object and has a ``"Frames"`` key near its start.

    Never raises; an unreadable or missing file is simply not DeepMimic.
    """
    try:
        with open(path, "rb") as handle:
            head = handle.read(65536)
    except OSError:
        return False
    text = head.decode("utf-8", errors="replace").lstrip("\ufeff \t\r\n")
    return text.startswith("{") and re.search(r'"Frames"\s*:', text) is not None


def read_deepmimic(path: str | Path, character_path: str | Path | None = None) -> SourceMotion:
    """Read a DeepMimic motion file as canonical keypoints (metres, z up).

    ``character_path`` defaults to ``humanoid3d_character.txt`` beside the motion file, and to an
    embedded copy of the humanoid3d skeleton when that file does not exist. Raises
    :class:`MalformedFileError` (or :class:`ClipImportError` for a missing file) naming the file.
    """
    path = Path(path)
    data = _load_json(path)
    if not isinstance(data, dict):
        raise MalformedFileError(path, f"expected a JSON object, found {type(data).__name__}")
    if "Frames" not in data:
        hint = " (this looks like a character file)" if "Skeleton" in data else ""
        raise MalformedFileError(path, f'no "Frames" key; keys found: {sorted(data)}{hint}')
    character = _resolve_character(path, character_path)
    frames = _parse_frames(path, data["Frames"], character)
    loop = data.get("Loop", "none")

    durations = frames[:-1, 0]
    if np.any(durations <= 0):
        bad = int(np.flatnonzero(durations <= 0)[0])
        raise MalformedFileError(
            path, f"frame {bad} has duration {durations[bad]!r}; expected a positive duration"
        )
    dt = float(np.median(durations))
    irregular = bool(np.max(np.abs(durations - dt)) > _DURATION_TOLERANCE * dt)

    names, positions = _forward_kinematics(path, frames, character)
    positions = positions @ Y_UP_TO_Z_UP.T

    detection: dict[str, object] = {
        "units": "m",
        "up_axis": "+y",
        "t_pose_dropped": False,
        "loop": loop,
        "source_fps": 1.0 / dt,
        "rig_preset": "deepmimic_humanoid3d",
        "character": character.source,
        "resampled": irregular,
    }
    if irregular:
        times = np.concatenate([[0.0], np.cumsum(durations)])
        count = int(math.floor(times[-1] / dt + 1e-6)) + 1
        new_times = np.arange(count) * dt
        flat = positions.reshape(len(times), -1)
        resampled = np.stack(
            [np.interp(new_times, times, flat[:, c]) for c in range(flat.shape[1])], axis=1
        )
        positions = resampled.reshape(count, *positions.shape[1:])
        detection["resample_note"] = (
            f"frame durations vary from {durations.min():.6f} to {durations.max():.6f} s; "
            f"{len(times)} frames resampled by linear interpolation to {count} frames at the "
            f"median {dt:.6f} s"
        )

    pelvis_z = positions[:, names.index("pelvis"), 2]
    root_height_lost = bool(np.ptp(pelvis_z) < 1e-6)

    name = path.stem
    if name.startswith(_NAME_PREFIX):
        name = name[len(_NAME_PREFIX):]
    return SourceMotion(
        name=name,
        source_path=str(path),
        format="deepmimic",
        fps=1.0 / dt,
        keypoints_m=positions,
        keypoint_names=tuple(names),
        detection=detection,
        root_height_lost=root_height_lost,
    )


# --------------------------------------------------------------------------------------------
# Parsing


def _load_json(path: Path) -> object:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ClipImportError(path, "no such file") from None
    except IsADirectoryError:
        raise ClipImportError(path, "is a directory, expected a DeepMimic JSON file") from None
    except UnicodeDecodeError as exc:
        raise MalformedFileError(path, f"not UTF-8 text ({exc.reason})") from None
    except OSError as exc:
        raise ClipImportError(path, f"cannot be read: {exc.strerror or exc}") from None
    if not text.strip():
        raise MalformedFileError(path, "the file is empty; expected a DeepMimic JSON object")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise MalformedFileError(
            path, f"invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from None


def _parse_frames(path: Path, raw: object, character: _Character) -> np.ndarray:
    if not isinstance(raw, list):
        raise MalformedFileError(path, f'"Frames" must be a list, found {type(raw).__name__}')
    if len(raw) == 0:
        raise MalformedFileError(path, '"Frames" is empty; expected at least 2 frames')
    expected = character.row_length
    rows = []
    for i, row in enumerate(raw):
        if not isinstance(row, list):
            raise MalformedFileError(path, f"frame {i} is a {type(row).__name__}, expected a list")
        if len(row) != expected:
            raise MalformedFileError(
                path,
                f"frame {i} has {len(row)} numbers, expected {expected} (duration, root position "
                f"3, root quaternion 4, joints {expected - 8})",
            )
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in row):
            raise MalformedFileError(path, f"frame {i} holds a value that is not a number")
        values = np.asarray(row, dtype=float)
        if not np.all(np.isfinite(values)):
            column = int(np.flatnonzero(~np.isfinite(values))[0])
            raise MalformedFileError(
                path, f"frame {i} holds NaN or inf (value {column}: {values[column]!r})"
            )
        rows.append(values)
    if len(rows) < 2:
        raise MalformedFileError(path, f"needs at least 2 frames, found {len(rows)}")
    return np.stack(rows)


def _resolve_character(path: Path, character_path: str | Path | None) -> _Character:
    if character_path is None:
        default = path.parent / _CHARACTER_FILE
        if not default.is_file():
            return _embedded_character()
        character_path = default
    character_path = Path(character_path)
    data = _load_json(character_path)
    return _parse_character(character_path, data)


def _embedded_character() -> _Character:
    joints = tuple(
        _Joint(i, name, kind, parent, np.array([x, y, z]))
        for i, name, kind, parent, x, y, z in _EMBEDDED_JOINTS
    )
    toe = np.array(_DEFAULT_TOE_OFFSET)
    return _Character(
        joints=joints,
        source="embedded",
        toe_offset={"left_ankle": toe, "right_ankle": toe},
        head_offset=np.array(_DEFAULT_HEAD_OFFSET),
    )


def _number(path: Path, entry: dict, key: str, default: float | None = None) -> float:
    value = entry.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise MalformedFileError(
            path, f"{entry.get('Name', '?')!r}: {key} must be a finite number, found {value!r}"
        )
    return float(value)


def _parse_character(path: Path, data: object) -> _Character:
    try:
        entries = data["Skeleton"]["Joints"]  # type: ignore[index]
    except (TypeError, KeyError):
        raise MalformedFileError(path, 'expected a character file with "Skeleton": {"Joints"}')
    if not isinstance(entries, list) or not entries:
        raise MalformedFileError(path, '"Skeleton"/"Joints" must be a non-empty list')
    joints = []
    for entry in entries:
        if not isinstance(entry, dict):
            raise MalformedFileError(path, "each joint must be a JSON object")
        kind = str(entry.get("Type", "")).lower()
        if kind not in _DOFS:
            raise MalformedFileError(
                path, f"joint {entry.get('Name')!r} has type {kind!r}; supported: {list(_DOFS)}"
            )
        for key in ("AttachThetaX", "AttachThetaY", "AttachThetaZ"):
            if _number(path, entry, key, 0.0) != 0.0:
                raise MalformedFileError(
                    path, f"joint {entry.get('Name')!r} has a non-zero {key}; not supported"
                )
        joints.append(
            _Joint(
                id=int(_number(path, entry, "ID")),
                name=str(entry.get("Name", "")),
                type=kind,
                parent=int(_number(path, entry, "Parent")),
                attach=np.array([_number(path, entry, f"Attach{a}") for a in "XYZ"]),
            )
        )
    joints.sort(key=lambda j: j.id)
    if [j.id for j in joints] != list(range(len(joints))):
        raise MalformedFileError(path, f"joint IDs must be 0..{len(joints) - 1}")
    if joints[0].parent != -1 or joints[0].type != "none":
        raise MalformedFileError(path, "joint 0 must be the root (type none, parent -1)")
    for joint in joints[1:]:
        if not 0 <= joint.parent < joint.id:
            raise MalformedFileError(
                path, f"joint {joint.name!r} (ID {joint.id}) has parent {joint.parent}; "
                "expected a joint with a lower ID"
            )
        if joint.type == "none":
            raise MalformedFileError(path, f"joint {joint.name!r}: only the root may be 'none'")
    names = [j.name for j in joints]
    missing = [n for n in _NEEDED_JOINTS if n not in names]
    if missing:
        raise MalformedFileError(path, f"the skeleton has no joints {missing}; found {names}")

    bodies = {}
    for body in data.get("BodyDefs", []) if isinstance(data, dict) else []:  # type: ignore[union-attr]
        if isinstance(body, dict) and "Name" in body:
            bodies[str(body["Name"])] = body
    toe_offset = {}
    for ankle in ("left_ankle", "right_ankle"):
        body = bodies.get(ankle)
        if body is not None and str(body.get("Shape", "")).lower() == "box":
            cx, cy, cz = (_number(path, body, f"Attach{a}") for a in "XYZ")
            length, height = _number(path, body, "Param0"), _number(path, body, "Param1")
            toe_offset[ankle] = np.array(
                [cx - 0.5 * length + 0.75 * length, cy - 0.5 * height + 0.25 * height, cz]
            )
        else:
            toe_offset[ankle] = np.array(_DEFAULT_TOE_OFFSET)
    neck = bodies.get("neck")
    if neck is not None and str(neck.get("Shape", "")).lower() == "sphere":
        radius = 0.5 * _number(path, neck, "Param0")
        head_offset = np.array(
            [_number(path, neck, "AttachX"), _number(path, neck, "AttachY") - 0.5 * radius,
             _number(path, neck, "AttachZ")]
        )
    else:
        head_offset = np.array(_DEFAULT_HEAD_OFFSET)
    return _Character(tuple(joints), str(path), toe_offset, head_offset)


# --------------------------------------------------------------------------------------------
# Forward kinematics


def _quat_to_matrix(path: Path, quats: np.ndarray, what: str) -> np.ndarray:
    """(T, 4) wxyz -> (T, 3, 3), after normalising; a zero quaternion is an error."""
    norms = np.linalg.norm(quats, axis=1)
    if np.any(norms < 1e-8):
        bad = int(np.flatnonzero(norms < 1e-8)[0])
        raise MalformedFileError(path, f"frame {bad}: {what} quaternion has zero length")
    w, x, y, z = (quats / norms[:, None]).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=1,
    )


def _rot_z(angles: np.ndarray) -> np.ndarray:
    c, s = np.cos(angles), np.sin(angles)
    zero, one = np.zeros_like(angles), np.ones_like(angles)
    return np.stack(
        [np.stack([c, -s, zero], -1), np.stack([s, c, zero], -1), np.stack([zero, zero, one], -1)],
        axis=1,
    )


def _forward_kinematics(
    path: Path, frames: np.ndarray, character: _Character
) -> tuple[list[str], np.ndarray]:
    """World keypoint positions (T, K, 3), still y up, and their names in canonical order."""
    count = frames.shape[0]
    rotations = [None] * len(character.joints)
    positions = [None] * len(character.joints)
    positions[0] = frames[:, 1:4]
    rotations[0] = _quat_to_matrix(path, frames[:, 4:8], "root")
    column = 8
    for i, joint in enumerate(character.joints[1:], start=1):
        parent_rot = rotations[joint.parent]
        positions[i] = positions[joint.parent] + parent_rot @ joint.attach
        if joint.type == "spherical":
            local = _quat_to_matrix(path, frames[:, column:column + 4], joint.name)
            column += 4
        elif joint.type == "revolute":
            local = _rot_z(frames[:, column])
            column += 1
        else:  # fixed
            local = np.broadcast_to(np.eye(3), (count, 3, 3))
        rotations[i] = parent_rot @ local

    def point_in(joint_name: str, offset: np.ndarray) -> np.ndarray | None:
        i = character.index(joint_name)
        if i is None:
            return None
        return positions[i] + rotations[i] @ offset

    points: dict[str, np.ndarray] = {}
    for keypoint, joint_name in _JOINT_KEYPOINTS.items():
        i = character.index(joint_name)
        if i is not None:
            points[keypoint] = positions[i]
    for side in ("left", "right"):
        toe = point_in(f"{side}_ankle", character.toe_offset[f"{side}_ankle"])
        if toe is not None:
            points[f"{side}_toe"] = toe
    chest = character.index("chest")
    shoulders = [character.index(f"{s}_shoulder") for s in ("left", "right")]
    if chest is not None and all(s is not None and character.joints[s].parent == chest
                                 for s in shoulders):
        height = np.mean([character.joints[s].attach[1] for s in shoulders])
        points["neck"] = point_in("chest", np.array([0.0, _NECK_FRACTION * height, 0.0]))
    if character.head_offset is not None:
        head = point_in("neck", character.head_offset)
        if head is not None:
            points["head"] = head
    names = [n for n in KEYPOINT_NAMES if n in points]
    return names, np.stack([points[n] for n in names], axis=1)
