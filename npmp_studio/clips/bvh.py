"""BVH importer for any humanoid rig: parse, forward kinematics, canonical keypoints.

``read_bvh(path)`` returns a :class:`~npmp_studio.clips.source.SourceMotion` in metres, z up,
with the leading T-pose frame (if any) dropped. Everything that differs between rigs is
detected from the file, not assumed, and recorded in ``SourceMotion.detection``:

- ``rig_preset`` / ``mapping``: which bones are the keypoints (:mod:`rig_presets`, or the
  caller's ``mapping``);
- ``up_axis``: the file axis (with sign) along which head-minus-feet points in most frames;
  the clip is rotated (a proper rotation, never a mirror) so that it becomes +z;
- ``units``: from the leg length (hip-knee-ankle), the unit that makes it closest to 0.9 m;
- ``t_pose_dropped``: frame 0 has both arms near horizontal and jumps away from frame 1 far
  more than the following frames move;
- ``root_height_lost`` (also a field of ``SourceMotion``): the pelvis height is constant
  (std below 2 mm) over the clip.

BVH conventions used: Euler channels are applied in the order listed (``R = R_ch1 @ R_ch2 @
R_ch3``, degrees); any subset of the six channels on any joint. Position channels are added to
the joint's OFFSET unless their values sit on the OFFSET (then they replace it); which one was
found is ``detection["position_channels"]``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from npmp_studio.clips.keypoints import KEYPOINT_NAMES, REQUIRED_KEYPOINTS
from npmp_studio.clips.rig_presets import choose_preset, find_bone
from npmp_studio.clips.source import SourceMotion
from npmp_studio.errors import MalformedFileError, UnmappedRigError

__all__ = ["read_bvh", "looks_like_bvh", "parse_bvh", "BvhJoint", "BvhFile", "forward_kinematics"]

_CHANNEL_NAMES = {
    f"{axis}{kind}": (kind, "xyz".index(axis))
    for axis in "xyz"
    for kind in ("position", "rotation")
}

UNIT_SCALES_M: dict[str, float] = {
    "m": 1.0,
    "dm": 0.1,
    "cm": 0.01,
    "mm": 0.001,
    "in": 0.0254,
    "cmu_asf": 0.0254 / 0.45,  # CMU ASF length unit (ASF "length 0.45": 1/0.45 inch)
}
"""Candidate length units -> metres per unit."""

TYPICAL_LEG_LENGTH_M = 0.9
"""Hip-to-knee plus knee-to-ankle of an adult, the reference for unit detection."""

ROOT_HEIGHT_LOST_STD_M = 0.002
"""Pelvis height standard deviation below which the vertical root motion counts as lost."""


@dataclass
class BvhJoint:
    name: str
    parent: int
    """Index of the parent joint in ``BvhFile.joints``, -1 for a root."""
    offset: np.ndarray
    channels: tuple[str, ...]
    """Lower-case channel names as listed, e.g. ``("xposition", "zrotation", ...)``."""
    channel_start: int
    """Column of the first channel in the motion table."""
    end_site: np.ndarray | None = None


@dataclass
class BvhFile:
    path: str
    joints: list[BvhJoint]
    frame_time_s: float
    motion: np.ndarray
    """(T, C) channel values, in file order."""
    notes: dict[str, object] = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])


# --------------------------------------------------------------------------------------------
# Parsing


_TOKEN = re.compile(r"[{}]|[^\s{}]+")


def _read_text(path: Path) -> str:
    if not path.exists():
        raise MalformedFileError(path, "file not found")
    if path.is_dir():
        raise MalformedFileError(path, "is a directory, expected a .bvh file")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise MalformedFileError(path, f"cannot be read: {exc}") from exc
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return raw.decode("latin-1")


def looks_like_bvh(path) -> bool:
    """Cheap sniff: the file starts with ``HIERARCHY`` (after whitespace / a BOM)."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(512)
    except (OSError, TypeError, ValueError):
        return False
    text = head.decode("latin-1").lstrip("\ufeff\xef\xbb\xbf \t\r\n")
    return text[:9].upper() == "HIERARCHY"


class _Tokens:
    def __init__(self, path: Path, lines: list[str]):
        self.path = path
        self.items: list[tuple[str, int]] = [
            (tok, lineno)
            for lineno, line in enumerate(lines, start=1)
            for tok in _TOKEN.findall(line)
        ]
        self.pos = 0

    def peek(self) -> str | None:
        return self.items[self.pos][0] if self.pos < len(self.items) else None

    def line(self) -> int:
        if self.pos < len(self.items):
            return self.items[self.pos][1]
        return self.items[-1][1] if self.items else 1

    def next(self, what: str) -> str:
        if self.pos >= len(self.items):
            raise MalformedFileError(self.path, f"HIERARCHY ends early: expected {what}")
        tok = self.items[self.pos][0]
        self.pos += 1
        return tok

    def expect(self, literal: str) -> None:
        line = self.line()
        tok = self.next(f"'{literal}'")
        if tok.upper() != literal.upper():
            raise MalformedFileError(
                self.path, f"line {line}: expected '{literal}' in HIERARCHY, found '{tok}'"
            )

    def number(self, what: str) -> float:
        line = self.line()
        tok = self.next(what)
        try:
            value = float(tok)
        except ValueError:
            raise MalformedFileError(
                self.path, f"line {line}: expected a number for {what}, found '{tok}'"
            ) from None
        if not np.isfinite(value):
            raise MalformedFileError(self.path, f"line {line}: {what} is {tok}")
        return value


def _parse_hierarchy(path: Path, lines: list[str]) -> list[BvhJoint]:
    toks = _Tokens(path, lines)
    toks.expect("HIERARCHY")
    joints: list[BvhJoint] = []
    n_channels = 0

    def parse_joint(parent: int, keyword_line: int) -> None:
        nonlocal n_channels
        name = toks.next("a joint name")
        # Names with spaces ("Bip01 L Thigh") run until the opening brace.
        while toks.peek() is not None and toks.peek() != "{":
            name += " " + toks.next("'{'")
        toks.expect("{")
        offset: np.ndarray | None = None
        channels: tuple[str, ...] = ()
        index = len(joints)
        joint = BvhJoint(name, parent, np.zeros(3), (), n_channels)
        joints.append(joint)
        while True:
            line = toks.line()
            tok = toks.next(f"'}}' closing joint {name}")
            key = tok.upper()
            if key == "OFFSET":
                offset = np.array([toks.number(f"OFFSET of {name}") for _ in range(3)])
            elif key == "CHANNELS":
                count_tok = toks.next(f"the channel count of {name}")
                try:
                    count = int(count_tok)
                except ValueError:
                    raise MalformedFileError(
                        path, f"line {line}: CHANNELS of {name}: expected a count, found '{count_tok}'"
                    ) from None
                if not 0 <= count <= 6:
                    raise MalformedFileError(
                        path, f"line {line}: CHANNELS of {name}: expected 0 to 6, found {count}"
                    )
                names = []
                for _ in range(count):
                    ch = toks.next(f"a channel name of {name}").lower()
                    if ch not in _CHANNEL_NAMES:
                        raise MalformedFileError(
                            path,
                            f"line {line}: unknown channel '{ch}' of {name}; expected "
                            "X/Y/Z position or rotation",
                        )
                    names.append(ch)
                if len(set(names)) != len(names):
                    raise MalformedFileError(path, f"line {line}: repeated channel in {name}")
                channels = tuple(names)
                joint.channel_start = n_channels
                n_channels += count
            elif key in ("JOINT", "ROOT"):
                parse_joint(index, line)
            elif key == "END":
                toks.expect("Site")
                toks.expect("{")
                toks.expect("OFFSET")
                end = np.array([toks.number(f"End Site OFFSET of {name}") for _ in range(3)])
                toks.expect("}")
                joint.end_site = end
            elif tok == "}":
                break
            else:
                raise MalformedFileError(
                    path, f"line {line}: unexpected '{tok}' in joint {name} of HIERARCHY"
                )
        if offset is None:
            raise MalformedFileError(path, f"line {keyword_line}: joint {name} has no OFFSET")
        joint.offset = offset
        joint.channels = channels

    while toks.peek() is not None:
        line = toks.line()
        tok = toks.next("ROOT")
        if tok.upper() != "ROOT":
            raise MalformedFileError(path, f"line {line}: expected ROOT in HIERARCHY, found '{tok}'")
        parse_joint(-1, line)
    if not joints:
        raise MalformedFileError(path, "HIERARCHY has no ROOT joint")
    return joints


def _header_value(path: Path, line: str, lineno: int, label: str) -> float:
    """The number after ``Frames:`` / ``Frame Time:`` on ``line``."""
    pattern = label.replace(" ", r"\s+")
    match = re.match(rf"\s*{pattern}\s*:?\s*(\S+)\s*$", line, re.IGNORECASE)
    if match is None:
        raise MalformedFileError(
            path, f"line {lineno}: expected '{label}: <number>' after MOTION, found {line.strip()!r}"
        )
    try:
        return float(match.group(1))
    except ValueError:
        raise MalformedFileError(
            path, f"line {lineno}: '{label}' is not a number: {match.group(1)!r}"
        ) from None


def parse_bvh(path: str | Path) -> BvhFile:
    """Parse a BVH file into its joints and (T, C) channel table. Raises MalformedFileError."""
    path = Path(path)
    text = _read_text(path)
    if not text.strip():
        raise MalformedFileError(path, "file is empty")
    lines = text.splitlines()
    first = next(i for i, l in enumerate(lines) if l.strip())
    if lines[first].split()[0].upper() != "HIERARCHY":
        raise MalformedFileError(
            path, f"not a BVH file: expected it to start with HIERARCHY, found {lines[first].strip()[:40]!r}"
        )
    motion_at = next((i for i, l in enumerate(lines) if l.strip().upper() == "MOTION"), None)
    if motion_at is None:
        raise MalformedFileError(path, "no MOTION section (file truncated in HIERARCHY?)")
    joints = _parse_hierarchy(path, lines[:motion_at])
    n_channels = sum(len(j.channels) for j in joints)

    rest = [(i + 1, l) for i, l in enumerate(lines[motion_at + 1 :], start=motion_at + 1) if l.strip()]
    if len(rest) < 2:
        raise MalformedFileError(path, "MOTION section ends before 'Frames:' and 'Frame Time:'")
    frames_f = _header_value(path, rest[0][1], rest[0][0], "Frames")
    frame_time = _header_value(path, rest[1][1], rest[1][0], "Frame Time")
    if frames_f != int(frames_f) or frames_f < 0:
        raise MalformedFileError(path, f"line {rest[0][0]}: Frames must be a whole number, found {frames_f}")
    frames = int(frames_f)
    if frames == 0:
        raise MalformedFileError(path, "Frames: 0, the file holds no motion")
    if not np.isfinite(frame_time) or frame_time <= 0:
        raise MalformedFileError(path, f"line {rest[1][0]}: Frame Time must be positive, found {frame_time}")

    data = rest[2:]
    notes: dict[str, object] = {}
    if len(data) > frames:
        notes["extra_rows_ignored"] = len(data) - frames
        data = data[:frames]
    token_rows = [l.split() for _, l in data]
    for f, (tokens, (lineno, _)) in enumerate(zip(token_rows, data)):
        if len(tokens) != n_channels:
            last = f == len(data) - 1 and len(tokens) < n_channels
            raise MalformedFileError(
                path,
                f"{'truncated motion: ' if last else ''}line {lineno} (frame {f}): expected "
                f"{n_channels} values (one per channel), found {len(tokens)}",
            )
    if len(data) < frames:
        end_line = data[-1][0] if data else rest[1][0]
        raise MalformedFileError(
            path,
            f"truncated motion: 'Frames: {frames}' but only {len(data)} rows of motion data "
            f"(file ends at line {end_line})",
        )
    try:
        motion = np.array([t for row in token_rows for t in row], dtype=np.float64)
    except ValueError:
        for f, (tokens, (lineno, _)) in enumerate(zip(token_rows, data)):
            for c, tok in enumerate(tokens):
                try:
                    float(tok)
                except ValueError:
                    raise MalformedFileError(
                        path,
                        f"line {lineno} (frame {f}): non-numeric value {tok!r} for channel "
                        f"{_channel_label(joints, c)}",
                    ) from None
        raise  # pragma: no cover
    motion = motion.reshape(frames, n_channels)
    bad = ~np.isfinite(motion)
    if bad.any():
        f, c = (int(v) for v in np.argwhere(bad)[0])
        raise MalformedFileError(
            path,
            f"line {data[f][0]} (frame {f}): value {data[f][1].split()[c]!r} for channel "
            f"{_channel_label(joints, c)} is NaN or inf ({int(bad.sum())} such values in the file)",
        )
    return BvhFile(str(path), joints, float(frame_time), motion, notes)


def _channel_label(joints: list[BvhJoint], column: int) -> str:
    for j in joints:
        if j.channel_start <= column < j.channel_start + len(j.channels):
            return f"{j.name}.{j.channels[column - j.channel_start]}"
    return str(column)


# --------------------------------------------------------------------------------------------
# Forward kinematics


def _axis_rotations(axis: int, angles_deg: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations about one coordinate axis."""
    a = np.deg2rad(angles_deg)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[:, axis, axis] = 1.0
    out[:, i, i] = c
    out[:, j, j] = c
    out[:, i, j] = -s
    out[:, j, i] = s
    return out


def _local_translation(joint: BvhJoint, motion: np.ndarray, replace: bool) -> np.ndarray:
    """(T, 3) translation of a joint in its parent's frame.

    Position channels are added to the OFFSET, or replace it on their axes with ``replace``.
    """
    frames = motion.shape[0]
    t = np.broadcast_to(joint.offset, (frames, 3)).copy()
    for k, c in enumerate(joint.channels):
        kind, axis = _CHANNEL_NAMES[c]
        if kind == "position":
            column = motion[:, joint.channel_start + k]
            t[:, axis] = column if replace else t[:, axis] + column
    return t


def _position_channels_ambiguous(bvh: BvhFile, needed: set[int]) -> bool:
    """Whether adding or replacing the OFFSET would differ for some needed joint."""
    for i in needed:
        joint = bvh.joints[i]
        axes = [_CHANNEL_NAMES[c][1] for c in joint.channels if _CHANNEL_NAMES[c][0] == "position"]
        if axes and np.any(np.abs(joint.offset[axes]) > 1e-9):
            return True
    return False


def _needed(bvh: BvhFile, joint_names: list[str] | None) -> tuple[list[int], set[int]]:
    joints = bvh.joints
    index = {j.name: i for i, j in reversed(list(enumerate(joints)))}
    wanted = list(range(len(joints))) if joint_names is None else [index[n] for n in joint_names]
    needed: set[int] = set()
    for i in wanted:
        while i >= 0 and i not in needed:
            needed.add(i)
            i = joints[i].parent
    return wanted, needed


def forward_kinematics(
    bvh: BvhFile, joint_names: list[str] | None = None, replace_offset: bool = False
) -> dict[str, np.ndarray]:
    """World positions (T, 3), in file units and axes, of ``joint_names`` (default: all).

    Only the requested joints and their ancestors are computed. Position channels are added
    to the joints' OFFSETs, or replace them with ``replace_offset``.
    """
    joints = bvh.joints
    wanted, needed = _needed(bvh, joint_names)
    frames = bvh.num_frames
    rot: dict[int, np.ndarray] = {}
    pos: dict[int, np.ndarray] = {}
    for i in sorted(needed):  # parents precede children in file order
        joint = joints[i]
        t_local = _local_translation(joint, bvh.motion, replace_offset)
        r_local = None
        for k, c in enumerate(joint.channels):
            kind, axis = _CHANNEL_NAMES[c]
            if kind != "rotation":
                continue
            r = _axis_rotations(axis, bvh.motion[:, joint.channel_start + k])
            r_local = r if r_local is None else r_local @ r
        if joint.parent < 0:
            pos[i] = t_local
            rot[i] = r_local if r_local is not None else np.broadcast_to(np.eye(3), (frames, 3, 3))
        else:
            rp = rot[joint.parent]
            pos[i] = pos[joint.parent] + np.einsum("tij,tj->ti", rp, t_local)
            rot[i] = rp if r_local is None else rp @ r_local
    return {joints[i].name: pos[i] for i in wanted}


# --------------------------------------------------------------------------------------------
# Detection


def _rotation_to_z_up(axis: int, sign: float) -> np.ndarray:
    """Proper rotation (det +1) taking the signed file axis onto +z."""
    up = np.zeros(3)
    up[axis] = sign
    z = np.array([0.0, 0.0, 1.0])
    if np.allclose(up, z):
        return np.eye(3)
    if np.allclose(up, -z):
        return np.diag([1.0, -1.0, -1.0])  # 180 degrees about x
    k = np.cross(up, z)  # unit, since up is perpendicular to z
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + kx + kx @ kx  # Rodrigues, 90 degrees


def _detect_up(kp: dict[str, np.ndarray]) -> tuple[int, float, float]:
    """(axis, sign, fraction of frames agreeing) of the head-minus-feet direction."""
    top = next(kp[n] for n in ("head", "neck", "chest", "pelvis") if n in kp)
    feet = 0.5 * (kp["left_ankle"] + kp["right_ankle"])
    v = top - feet
    axis = np.argmax(np.abs(v), axis=1)
    sign = np.sign(v[np.arange(len(v)), axis])
    votes = axis * 2 + (sign > 0)
    counts = np.bincount(votes, minlength=6)
    best = int(np.argmax(counts))
    return best // 2, (1.0 if best % 2 else -1.0), float(counts[best] / len(v))


def _floor_height(kp: dict[str, np.ndarray], axis: int, sign: float) -> float:
    """Low percentile over frames of the lowest foot keypoint's height (file units)."""
    feet = [kp[n] for n in ("left_ankle", "right_ankle", "left_toe", "right_toe") if n in kp]
    heights = sign * np.stack(feet, axis=1)[:, :, axis]
    return float(np.percentile(heights.min(axis=1), 5))


def _leg_length(kp: dict[str, np.ndarray]) -> float:
    lengths = []
    for side in ("left", "right"):
        thigh = np.linalg.norm(kp[f"{side}_knee"] - kp[f"{side}_hip"], axis=1)
        shin = np.linalg.norm(kp[f"{side}_ankle"] - kp[f"{side}_knee"], axis=1)
        lengths.append(np.median(thigh + shin))
    return float(np.mean(lengths))


def _detect_units(leg_length: float) -> tuple[str, float]:
    best = min(
        UNIT_SCALES_M.items(),
        key=lambda item: abs(np.log(leg_length * item[1] / TYPICAL_LEG_LENGTH_M)),
    )
    return best


def _detect_t_pose(kp: dict[str, np.ndarray]) -> tuple[bool, dict[str, float]]:
    """Is frame 0 a T-pose that is not part of the motion? ``kp`` in metres, z up."""
    frames = len(kp["pelvis"])
    if frames < 4:
        return False, {}
    names = list(kp)
    stack = np.stack([kp[n] for n in names], axis=1)  # (T, K, 3)
    rel = stack - stack[:, :1]
    step = np.linalg.norm(np.diff(rel, axis=0), axis=2).mean(axis=1)  # (T-1,)
    typical = float(np.median(step[1 : min(len(step), 61)]))
    jump = float(step[0])
    info = {"first_step_m": jump, "typical_step_m": typical}
    discontinuous = jump > max(0.03, 8.0 * typical)
    arms = []
    for side in ("left", "right"):
        hand = next((f"{side}_{j}" for j in ("wrist", "elbow") if f"{side}_{j}" in kp), None)
        if f"{side}_shoulder" not in kp or hand is None:
            continue
        arm = kp[hand][0] - kp[f"{side}_shoulder"][0]
        arms.append(abs(arm[2]) / max(np.linalg.norm(arm), 1e-9))
    if arms:
        info["arm_elevation_sine"] = float(max(arms))
        return bool(discontinuous and len(arms) == 2 and max(arms) < 0.35), info
    return bool(jump > max(0.05, 15.0 * typical)), info


# --------------------------------------------------------------------------------------------
# Import


def _unmapped(path, bvh: BvhFile, problem: str) -> UnmappedRigError:
    bones = bvh.names
    example = ", ".join(f'"{k}": "<bone>"' for k in REQUIRED_KEYPOINTS[:3])
    return UnmappedRigError(
        path,
        f"{problem}. Bones found ({len(bones)}): {', '.join(bones)}. "
        f"Pass a bone map: read_bvh(path, mapping={{...}}) in Python, or on the CLI "
        f"--bone-map bone_map.json with a JSON object of keypoint -> bone name, e.g. "
        f"{{{example}, ...}}. Required keypoints: {', '.join(REQUIRED_KEYPOINTS)}; optional: "
        f"{', '.join(k for k in KEYPOINT_NAMES if k not in REQUIRED_KEYPOINTS)}.",
    )


def _resolve_mapping(
    path, bvh: BvhFile, mapping: dict[str, str] | None
) -> tuple[str, dict[str, str]]:
    names = bvh.names
    parents = {j.name: (bvh.joints[j.parent].name if j.parent >= 0 else None) for j in bvh.joints}
    preset, resolved = choose_preset(names, parents)
    if mapping:
        unknown = [k for k in mapping if k not in KEYPOINT_NAMES]
        if unknown:
            raise _unmapped(
                path, bvh, f"bone map names unknown keypoints {unknown}; keypoints are {list(KEYPOINT_NAMES)}"
            )
        missing_bones = []
        for keypoint, bone in mapping.items():
            if bone is None:
                resolved.pop(keypoint, None)
                continue
            found = find_bone(names, str(bone))
            if found is None:
                missing_bones.append(f"{keypoint} -> {bone!r}")
            else:
                resolved[keypoint] = found
        if missing_bones:
            raise _unmapped(path, bvh, f"bone map names bones the rig does not have: {missing_bones}")
        preset = "custom" if preset is None else f"{preset}+custom"
    missing = [k for k in REQUIRED_KEYPOINTS if k not in resolved]
    if missing:
        raise _unmapped(
            path, bvh, f"no bone preset maps this rig (keypoints without a bone: {', '.join(missing)})"
        )
    ordered = {k: resolved[k] for k in KEYPOINT_NAMES if k in resolved}
    return preset or "custom", ordered


def read_bvh(path: str | Path, mapping: dict[str, str] | None = None) -> SourceMotion:
    """Import a BVH file as canonical keypoints (metres, z up, T-pose dropped).

    ``mapping`` (canonical keypoint -> bone name; ``None`` as a bone drops that keypoint)
    overrides the automatically chosen preset. Raises :class:`MalformedFileError` for broken
    files and :class:`UnmappedRigError` when the rig's bones cannot be mapped.
    """
    bvh = parse_bvh(path)
    preset, bone_map = _resolve_mapping(path, bvh, mapping)
    bones = list(dict.fromkeys(bone_map.values()))
    positions = forward_kinematics(bvh, bones)
    kp = {k: positions[b] for k, b in bone_map.items()}
    up_axis, up_sign, up_conf = _detect_up(kp)
    leg_raw = _leg_length(kp)
    if not np.isfinite(leg_raw) or leg_raw <= 0:
        raise MalformedFileError(path, "the legs have zero length; cannot detect units")
    needed = _needed(bvh, bones)[1]
    has_positions = any(
        _CHANNEL_NAMES[c][0] == "position" for i in needed for c in bvh.joints[i].channels
    )
    position_channels: str | None = "offset_zero" if has_positions else None
    if _position_channels_ambiguous(bvh, needed):
        # Some exporters write position channels relative to the OFFSET, others absolute:
        # keep the reading whose feet stand nearest the height-0 floor.
        replaced = forward_kinematics(bvh, bones, replace_offset=True)
        kp_replaced = {k: replaced[b] for k, b in bone_map.items()}
        floor_add = _floor_height(kp, up_axis, up_sign)
        floor_replace = _floor_height(kp_replaced, up_axis, up_sign)
        position_channels = "added_to_offset"
        if abs(floor_replace) < abs(floor_add):
            kp, position_channels = kp_replaced, "replace_offset"
    units, scale = _detect_units(leg_raw)
    rot = _rotation_to_z_up(up_axis, up_sign) * scale
    kp = {k: v @ rot.T for k, v in kp.items()}

    t_pose, t_info = _detect_t_pose(kp)
    start = 1 if t_pose else 0
    keypoint_names = tuple(kp)
    stack = np.stack([kp[k][start:] for k in keypoint_names], axis=1)
    pelvis_z_std = float(np.std(stack[:, 0, 2]))
    root_height_lost = pelvis_z_std < ROOT_HEIGHT_LOST_STD_M

    frame_time = bvh.frame_time_s
    fps = 1.0 / frame_time
    if abs(fps - round(fps)) < 5e-4 * fps:  # frame times are printed with ~6 digits
        fps = float(round(fps))
    detection: dict[str, object] = {
        "rig_preset": preset,
        "mapping": dict(bone_map),
        "bones_found": len(bvh.joints),
        "root_bone": bvh.joints[0].name,
        "units": units,
        "unit_scale_m": scale,
        "leg_length_m": leg_raw * scale,
        "up_axis": ("+" if up_sign > 0 else "-") + "xyz"[up_axis],
        "up_axis_agreement": up_conf,
        "t_pose_dropped": t_pose,
        **{f"t_pose_{k}": v for k, v in t_info.items()},
        "source_fps": fps,
        "frame_time_s": frame_time,
        "frames_in_file": bvh.num_frames,
        "frames": int(stack.shape[0]),
        "pelvis_height_std_m": pelvis_z_std,
        "root_height_lost": root_height_lost,
        "position_channels": position_channels,
        **bvh.notes,
    }
    return SourceMotion(
        name=Path(path).stem,
        source_path=str(path),
        format="bvh",
        fps=fps,
        keypoints_m=stack,
        keypoint_names=keypoint_names,
        detection=detection,
        root_height_lost=root_height_lost,
    )
