"""Keypoints of any source rig -> joint angles of the CMU humanoid, by per-frame IK with mink.

Steps: resample to the control step; rescale each source bone to the humanoid's bone length
(keeping its direction) and the pelvis path by the leg-length ratio; per-frame IK on keypoint
positions with the model's joint limits (minus a margin) and a posture pull, warm-started from
the previous frame; feet grounded without penetration; a report of what was achieved.
"""

from __future__ import annotations

from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from npmp_studio.clips.features import body_positions
from npmp_studio.clips.grounding import GroundingConfig, ground
from npmp_studio.clips.report import measure
from npmp_studio.clips.keypoints import KEYPOINT_BODY, KEYPOINT_NAMES, KEYPOINT_PARENT
from npmp_studio.clips.source import SourceMotion
from npmp_studio.clips.trajectory import RetargetReport
from npmp_studio.humanoid import CONTROL_DT_S, Humanoid, load_humanoid

_SPINE_JOINT_PREFIXES = ("lowerback", "upperback", "thorax", "lowerneck", "upperneck", "head", "lclavicle", "rclavicle")


@dataclass(frozen=True)
class RetargetConfig:
    """IK settings (values measured to work on the shared clips; see docs/RESULTS.md)."""

    dt_s: float = CONTROL_DT_S
    limit_margin_rad: float = 0.05
    """Keep joints this far inside their ranges: references at the limits are hard to track."""
    posture_cost: float = 0.01
    spine_posture_factor: float = 10.0
    """Extra posture pull on spine, neck and clavicles, which the keypoints barely constrain.
    It costs keypoint error (1.98 cm mean with 1, 2.06 cm with 10 on six test clips) but keeps
    the spine off its limits, where the servos cannot hold it (experts notes)."""
    foot_cost: float = 3.0
    """Position cost of ankles and toes relative to the other keypoints (1.0)."""
    first_frame_iterations: int = 200
    iterations_per_frame: int = 12
    ik_step_s: float = 0.25
    damping: float = 1e-3
    rescale_bones: bool = True
    grounding: GroundingConfig = GroundingConfig()


def resample(positions: np.ndarray, source_fps: float, dt_s: float) -> np.ndarray:
    """(T, K, 3) -> (T', K, 3) by linear interpolation onto a ``dt_s`` grid."""
    num_frames = positions.shape[0]
    source_times = np.arange(num_frames) / source_fps
    times = np.arange(0.0, source_times[-1] + 1e-9, dt_s)
    flat = positions.reshape(num_frames, -1)
    out = np.stack([np.interp(times, source_times, flat[:, i]) for i in range(flat.shape[1])], axis=1)
    return out.reshape(len(times), *positions.shape[1:])


def _present_parent(name: str, present: set[str]) -> str | None:
    parent = KEYPOINT_PARENT[name]
    while parent is not None and parent not in present:
        parent = KEYPOINT_PARENT[parent]
    return parent


def humanoid_keypoint_positions(body: Humanoid, qpos: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """(T, K, 3) positions of the canonical keypoints on the humanoid."""
    return body_positions(body, qpos, body.body_ids([KEYPOINT_BODY[n] for n in names]))


def _leg_length(positions: np.ndarray, names: tuple[str, ...]) -> float:
    index = {n: i for i, n in enumerate(names)}
    lengths = []
    for side in ("left", "right"):
        hip, knee, ankle = (positions[:, index[f"{side}_{j}"]] for j in ("hip", "knee", "ankle"))
        lengths.append(np.linalg.norm(knee - hip, axis=-1) + np.linalg.norm(ankle - knee, axis=-1))
    return float(np.median(np.concatenate(lengths)))


_TRUNK_KEYPOINTS = ("chest", "neck", "head", "left_shoulder", "right_shoulder")
"""Placed from the hip midpoint rather than along the spine chain: rigs disagree on where their
spine and neck joints sit, and an error there would swing the shoulders and head."""


def _pelvis_frame(keypoints: np.ndarray, index: dict[str, int]) -> tuple[np.ndarray, np.ndarray]:
    """Hip midpoint ``(T, 3)`` and pelvis axes ``(T, 3, 3)`` (columns: left, forward, up)."""
    left_hip, right_hip = keypoints[:, index["left_hip"]], keypoints[:, index["right_hip"]]
    middle = 0.5 * (left_hip + right_hip)
    upper = next((n for n in ("chest", "neck", "head") if n in index), None)
    left = _unit(left_hip - right_hip)
    up_hint = _unit(keypoints[:, index[upper]] - middle) if upper else np.array([0.0, 0.0, 1.0])
    forward = _unit(np.cross(left, up_hint))
    up = np.cross(forward, left)
    return middle, np.stack([left, forward, up], axis=-1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def rescale_to_humanoid(body: Humanoid, source: np.ndarray, names: tuple[str, ...]) -> tuple[np.ndarray, float]:
    """Source keypoints with every bone set to the humanoid's length, directions kept.

    The hip midpoint's path is scaled by the leg-length ratio (so stride length matches the
    body); hips sit at the humanoid's hip width along the source's hip axis; the pelvis keypoint
    (the humanoid's root, above and behind the hips) is placed by its offset in the pelvis
    frame, since source rigs put their "pelvis" joint in different places.
    Returns ``(T, K, 3)`` targets and the scale applied to the path.
    """
    neutral = humanoid_keypoint_positions(body, body.standing_qpos()[None], names)
    index = {n: i for i, n in enumerate(names)}
    scale = _leg_length(neutral, names) / _leg_length(source, names)
    neutral_middle, neutral_axes = _pelvis_frame(neutral, index)
    middle, axes = _pelvis_frame(source, index)
    out = np.zeros_like(source)
    new_middle = middle * scale
    half_width = 0.5 * np.linalg.norm(neutral[0, index["left_hip"]] - neutral[0, index["right_hip"]])
    out[:, index["left_hip"]] = new_middle + half_width * axes[..., 0]
    out[:, index["right_hip"]] = new_middle - half_width * axes[..., 0]
    root_offset = neutral_axes[0].T @ (neutral[0, index["pelvis"]] - neutral_middle[0])
    out[:, index["pelvis"]] = new_middle + axes @ root_offset
    placed = {"pelvis", "left_hip", "right_hip"}
    present = set(names)
    for name in (n for n in KEYPOINT_PARENT if n in present and n not in placed):  # parents first
        parent = "pelvis" if name in _TRUNK_KEYPOINTS else _present_parent(name, present)
        i = index[name]
        if parent == "pelvis":  # measured from the hip midpoint, which all rigs agree on
            base_source, base_new, base_neutral = middle, new_middle, neutral_middle[0]
        else:
            p = index[parent]
            base_source, base_new, base_neutral = source[:, p], out[:, p], neutral[0, p]
        length = np.linalg.norm(neutral[0, i] - base_neutral)
        out[:, i] = base_new + length * _unit(source[:, i] - base_source)
    return out, float(scale)


class KeypointIK:
    """Per-frame position IK of canonical keypoints on the humanoid (mink, daqp)."""

    def __init__(self, body: Humanoid, names: tuple[str, ...], config: RetargetConfig):
        self.body, self.names, self.config = body, names, config
        self.configuration = mink.Configuration(body.model)
        self.tasks = []
        for name in names:
            cost = config.foot_cost if name.endswith(("ankle", "toe")) else 1.0
            self.tasks.append(
                mink.FrameTask(f"walker/{KEYPOINT_BODY[name]}", "body", position_cost=cost, orientation_cost=0.0)
            )
        posture_cost = np.full(body.nv, config.posture_cost)
        posture_cost[:6] = 0.0  # the root is free
        for k, joint in enumerate(body.joint_names):
            if joint.startswith(_SPINE_JOINT_PREFIXES):
                posture_cost[body.joint_dof_adr[k]] *= config.spine_posture_factor
        self.posture = mink.PostureTask(body.model, cost=posture_cost)
        rest = body.standing_qpos()
        low, high = self._band(body, config)
        rest[body.joint_qpos_adr] = np.clip(rest[body.joint_qpos_adr], low, high)
        self.posture.set_target(rest)
        self.limits = [mink.ConfigurationLimit(body.model, min_distance_from_limits=config.limit_margin_rad)]

    @staticmethod
    def _band(body: Humanoid, config: RetargetConfig) -> tuple[np.ndarray, np.ndarray]:
        return (body.joint_range_rad[:, 0] + config.limit_margin_rad, body.joint_range_rad[:, 1] - config.limit_margin_rad)

    def solve(self, targets: np.ndarray, warm_start: np.ndarray, iterations: int) -> np.ndarray:
        """(K, 3) targets -> (nq,) pose, starting from ``warm_start``."""
        for task, target in zip(self.tasks, targets):
            task.set_target(mink.SE3.from_translation(target))
        self.configuration.update(warm_start)
        for _ in range(iterations):
            velocity = mink.solve_ik(
                self.configuration,
                self.tasks + [self.posture],
                self.config.ik_step_s,
                "daqp",
                damping=self.config.damping,
                limits=self.limits,
            )
            self.configuration.integrate_inplace(velocity, self.config.ik_step_s)
        return self.configuration.q.copy()


def _initial_pose(body: Humanoid, targets: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """Standing pose placed at the first frame's pelvis, facing the way the hips face."""
    index = {n: i for i, n in enumerate(names)}
    qpos = body.standing_qpos()
    qpos[:3] = targets[index["pelvis"]]
    left = targets[index["left_hip"]] - targets[index["right_hip"]]
    heading = np.arctan2(left[1], left[0]) - np.pi / 2  # forward is 90 deg clockwise of "left"
    data = body.new_data()
    data.qpos[:] = qpos
    mujoco.mj_kinematics(body.model, data)
    neutral_left = data.xpos[body.body_id("lfemur")] - data.xpos[body.body_id("rfemur")]
    neutral_heading = np.arctan2(neutral_left[1], neutral_left[0]) - np.pi / 2
    turn = np.zeros(4)
    mujoco.mju_axisAngle2Quat(turn, np.array([0.0, 0.0, 1.0]), heading - neutral_heading)
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, turn, qpos[3:7])
    qpos[3:7] = quat
    return qpos


def keypoint_errors_cm(body: Humanoid, qpos: np.ndarray, targets: np.ndarray, names: tuple[str, ...] = KEYPOINT_NAMES) -> np.ndarray:
    """(T, K) distance between the humanoid's keypoints and ``targets (T, K, 3)``, in cm (NaN
    where a target is NaN)."""
    return 100.0 * np.linalg.norm(humanoid_keypoint_positions(body, qpos, names) - targets, axis=-1)


def full_keypoints(targets: np.ndarray, names: tuple[str, ...]) -> np.ndarray:
    """(T, K, 3) targets of ``names`` spread into all 18 ``KEYPOINT_NAMES`` (NaN elsewhere)."""
    out = np.full((targets.shape[0], len(KEYPOINT_NAMES), 3), np.nan)
    for k, name in enumerate(names):
        out[:, KEYPOINT_NAMES.index(name)] = targets[:, k]
    return out


def retarget(
    source: SourceMotion, config: RetargetConfig = RetargetConfig()
) -> tuple[np.ndarray, RetargetReport, np.ndarray]:
    """Joint-angle reference ``qpos (T, nq)`` at ``config.dt_s``, its report and the mocap
    keypoints it was fitted to, ``(T, 18, 3)`` (see ``ReferenceTrajectory.mocap_keypoints_m``)."""
    body = load_humanoid()
    names = source.keypoint_names
    positions = resample(source.keypoints_m, source.fps, config.dt_s)
    if config.rescale_bones:
        targets, scale = rescale_to_humanoid(body, positions, names)
    else:
        targets, scale = positions, 1.0
    solver = KeypointIK(body, names, config)
    qpos = np.zeros((len(targets), body.nq))
    previous = _initial_pose(body, targets[0], names)
    for t, frame_targets in enumerate(targets):
        iterations = config.first_frame_iterations if t == 0 else config.iterations_per_frame
        previous = solver.solve(frame_targets, previous, iterations)
        qpos[t] = previous
    qpos, offset = ground(body, qpos, every_frame=source.root_height_lost, config=config.grounding)
    grounded_targets = targets.copy()
    grounded_targets[..., 2] += offset[:, None]
    notes = {
        **source.detection,
        "pelvis_path_scale": round(scale, 4),
        "height_offset_cm_mean": round(100.0 * float(offset.mean()), 3),
        "grounded_every_frame": bool(source.root_height_lost),
    }
    errors = keypoint_errors_cm(body, qpos, grounded_targets, names)
    report = measure(
        body, qpos, config.dt_s, keypoint_error_cm=errors, limit_margin_rad=config.limit_margin_rad, notes=notes,
        grounding=config.grounding,
    )
    return qpos, report, full_keypoints(grounded_targets, names)
