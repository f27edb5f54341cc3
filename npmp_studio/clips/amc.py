"""CMU AMC import: dm_control's ``parse_amc`` gives the suite CMU humanoid's joint angles, which
copy onto the 2020 walker by joint name (same axes and frames).

The suite body is smaller, so the root path is scaled by the leg-length ratio of the two models.
The report's keypoint error compares the 2020 walker's keypoints with the suite humanoid's,
its bones set to the walker's lengths (as for the keypoint importers): what clipping the joints
to the 2020 walker's ranges and grounding cost.
"""

from __future__ import annotations

import functools
from pathlib import Path

import mujoco
import numpy as np

from npmp_studio.clips.grounding import GroundingConfig, ground
from npmp_studio.clips.keypoints import KEYPOINT_BODY, KEYPOINT_NAMES
from npmp_studio.clips.report import measure
from npmp_studio.clips.retarget import (
    _leg_length,
    full_keypoints,
    humanoid_keypoint_positions,
    keypoint_errors_cm,
    rescale_to_humanoid,
)
from npmp_studio.clips.trajectory import RetargetReport
from npmp_studio.errors import MalformedFileError
from npmp_studio.humanoid import CONTROL_DT_S, load_humanoid


def looks_like_amc(path: str | Path) -> bool:
    """AMC files start with comments / ``:FULLY-SPECIFIED`` / ``:DEGREES`` then frame numbers."""
    try:
        with open(path, "r", errors="replace") as f:
            head = f.read(2048)
    except OSError:
        return False
    return ":FULLY-SPECIFIED" in head.upper() or ":DEGREES" in head.upper() or str(path).lower().endswith(".amc")


@functools.lru_cache(maxsize=1)
def _suite_physics():
    from dm_control.suite import humanoid_CMU

    return humanoid_CMU.Physics.from_xml_string(*humanoid_CMU.get_model_and_assets())


def _validate_text(path: Path) -> None:
    if not path.is_file():
        raise MalformedFileError(path, "no such file")
    text = path.read_text(errors="replace")
    if not text.strip():
        raise MalformedFileError(path, "the file is empty")
    frame_lines = [line for line in text.splitlines() if line.strip().isdigit()]
    if not frame_lines:
        raise MalformedFileError(path, "no frame numbers found: not an AMC motion file")
    for number, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if len(parts) > 1 and not line.startswith((":", "#")):
            try:
                values = [float(v) for v in parts[1:]]
            except ValueError:
                raise MalformedFileError(path, f"line {number}: non-numeric value in {line.strip()!r}") from None
            if not np.all(np.isfinite(values)):
                raise MalformedFileError(path, f"line {number}: NaN or inf value in {line.strip()!r}")


def read_amc(
    path: str | Path, *, dt_s: float = CONTROL_DT_S, grounding: GroundingConfig = GroundingConfig()
) -> tuple[np.ndarray, RetargetReport, np.ndarray]:
    """The 2020 walker's ``qpos (T, 63)`` at ``dt_s``, its report and the mocap keypoints
    ``(T, 18, 3)`` it is measured against."""
    from dm_control.suite.utils import parse_amc

    path = Path(path)
    _validate_text(path)
    physics = _suite_physics()
    try:
        converted = parse_amc.convert(str(path), physics, dt_s)
    except Exception as error:  # parse_amc raises bare errors on malformed frames
        raise MalformedFileError(path, f"parse_amc could not read it ({type(error).__name__}: {error})") from None
    suite_qpos = np.asarray(converted.qpos).T  # (T, nq_suite)
    if suite_qpos.shape[0] < 2 or not np.all(np.isfinite(suite_qpos)):
        raise MalformedFileError(path, "conversion gave fewer than 2 frames or non-finite values")

    body = load_humanoid()
    suite_model = physics.model.ptr
    names = KEYPOINT_NAMES
    suite_keypoints = _suite_keypoints(suite_model, suite_qpos, names)
    walker_neutral = humanoid_keypoint_positions(body, body.standing_qpos()[None], names)
    suite_neutral = _suite_keypoints(suite_model, _suite_standing(suite_model)[None], names)
    scale = _leg_length(walker_neutral, names) / _leg_length(suite_neutral, names)

    qpos = np.zeros((suite_qpos.shape[0], body.nq))
    qpos[:, :3] = suite_qpos[:, :3] * scale
    qpos[:, 3:7] = suite_qpos[:, 3:7] / np.linalg.norm(suite_qpos[:, 3:7], axis=1, keepdims=True)
    for k, joint in enumerate(body.joint_names):
        suite_joint = mujoco.mj_name2id(suite_model, mujoco.mjtObj.mjOBJ_JOINT, joint)
        qpos[:, body.joint_qpos_adr[k]] = suite_qpos[:, suite_model.jnt_qposadr[suite_joint]]
    joints = qpos[:, body.joint_qpos_adr]
    low, high = body.joint_range_rad[:, 0], body.joint_range_rad[:, 1]
    qpos[:, body.joint_qpos_adr] = np.clip(joints, low, high)

    qpos, offset = ground(body, qpos, every_frame=False, config=grounding)
    # The same yardstick as the keypoint importers: source bones at the walker's lengths.
    targets, _ = rescale_to_humanoid(body, suite_keypoints, names)
    targets[..., 2] += offset[:, None]
    notes = {"units": "amc", "pelvis_path_scale": round(float(scale), 4), "height_offset_cm_mean": round(100 * float(offset.mean()), 3)}
    notes["joint_frames_clipped_to_range"] = int(((joints < low) | (joints > high)).sum())
    errors = keypoint_errors_cm(body, qpos, targets, names)
    # No IK margin here: the copied angles are only clipped to the ranges, so "clamped" counts
    # frames with a joint at a limit itself.
    report = measure(body, qpos, dt_s, keypoint_error_cm=errors, limit_margin_rad=0.0, notes=notes, grounding=grounding)
    return qpos, report, full_keypoints(targets, names)


def _suite_standing(model: mujoco.MjModel) -> np.ndarray:
    qpos = model.qpos0.copy()
    qpos[3:7] = np.array([0.859, 1.0, 1.0, 0.859]) / np.linalg.norm([0.859, 1.0, 1.0, 0.859])
    return qpos


def _suite_keypoints(model: mujoco.MjModel, qpos: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, KEYPOINT_BODY[n]) for n in names]
    data = mujoco.MjData(model)
    out = np.zeros((qpos.shape[0], len(names), 3))
    for t in range(qpos.shape[0]):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        out[t] = data.xpos[ids]
    return out
