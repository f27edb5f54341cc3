"""Contact and height repair: stance soles on the floor and still, flight phases ballistic.

A Gauss-Newton IK over the whole trajectory moves the body (root included) as little as
possible: its keypoints stay near where the retargeted reference had them, the sole points of
every part in stance go to the floor, each held at one place for its whole stance run, and the
motion stays smooth (mocap jitter becomes acceleration spikes that no actuator can produce). Then, between
take-off and landing, the root is shifted so that the centre of mass follows a ballistic arc.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from npmp_studio.clips.keypoints import KEYPOINT_BODY
from npmp_studio.humanoid import Humanoid
from npmp_studio.references.contacts import PARTS, ContactPoint, _runs, flight_phases, part_points, point_bottom

GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class RepairConfig:
    contact_weight: float = 30.0
    """Weight of a stance sole point's position error against a keypoint's (1)."""
    posture_weight: float = 0.05
    """Pull of every joint towards its angle in the unrepaired reference."""
    smoothness_weight: float = 3.0
    """Weight of each frame's second difference (rad or m per frame^2) against keypoint error (m)."""
    iterations: int = 6
    damping: float = 1e-4
    sole_band_m: float = 0.02
    """Sole points of a stance part within this height of its lowest point carry it."""
    ballistic: bool = True


def sole_targets(body: Humanoid, qpos: np.ndarray, labels: np.ndarray, config: RepairConfig = RepairConfig()):
    """Per frame, a list of (point, target xyz): each carrying sole point of a stance run, at
    its mean horizontal position over the run and on the floor."""
    model = body.model
    data = body.new_data()
    points = {part: part_points(body, part) for part in PARTS}
    bottoms = {part: np.zeros((len(qpos), len(points[part]), 3)) for part in PARTS}
    for t in range(len(qpos)):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        for part in PARTS:
            for k, point in enumerate(points[part]):
                bottoms[part][t, k] = point_bottom(model, data, point)
    targets: list[list[tuple[ContactPoint, np.ndarray]]] = [[] for _ in range(len(qpos))]
    for j, part in enumerate(PARTS):
        for start, stop, stance in _runs(labels[:, j]):
            if not stance:
                continue
            run = bottoms[part][start:stop]  # (L, P, 3)
            above_lowest = run[:, :, 2] - run[:, :, 2].min(axis=1, keepdims=True)
            carrying = above_lowest.mean(axis=0) <= config.sole_band_m
            for k in np.flatnonzero(carrying):
                target = np.array([*run[:, k, :2].mean(axis=0), 0.0])
                for t in range(start, stop):
                    targets[t].append((points[part][k], target))
    return targets


class _TrajectoryIK:
    """Gauss-Newton over the whole trajectory: keypoints near the reference, stance soles on
    their targets, joints near the reference angles, and small second differences (no jitter).

    The unknowns are tangent-space updates of every frame, ``(T, nv)``; the normal equations
    are sparse and banded (frames couple only through the smoothness rows).
    """

    def __init__(self, body: Humanoid, config: RepairConfig):
        self.body, self.config = body, config
        self.model = body.model
        self.data = body.new_data()
        self.keypoint_ids = body.body_ids(list(KEYPOINT_BODY.values()))
        self.jacp = np.zeros((3, body.nv))

    def _frame_rows(self, qpos_t, keypoint_targets, sole_targets):
        """Residual (R,) and Jacobian (R, nv) of one frame's keypoint and sole terms."""
        model, data = self.model, self.data
        data.qpos[:] = qpos_t
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        rows, residuals = [], []
        for body_id, target in zip(self.keypoint_ids, keypoint_targets):
            mujoco.mj_jacBody(model, data, self.jacp, None, int(body_id))
            rows.append(self.jacp.copy())
            residuals.append(data.xpos[body_id] - target)
        weight = np.sqrt(self.config.contact_weight)
        for point, target in sole_targets:
            bottom = point_bottom(model, data, point)
            mujoco.mj_jac(model, data, self.jacp, None, bottom, int(model.geom_bodyid[point.geom]))
            rows.append(weight * self.jacp)
            residuals.append(weight * (bottom - target))
        return np.concatenate(residuals), np.concatenate(rows, axis=0)

    def solve(self, qpos: np.ndarray, keypoint_targets: np.ndarray, sole_targets) -> np.ndarray:
        from scipy import sparse
        from scipy.sparse.linalg import spsolve

        body, model, config = self.body, self.model, self.config
        num_frames, nv = len(qpos), body.nv
        joint_mask = np.arange(nv) >= 6
        low, high = body.joint_range_rad[:, 0], body.joint_range_rad[:, 1]
        current = qpos.copy()
        smooth = sparse.diags([1.0, -2.0, 1.0], [0, 1, 2], shape=(max(num_frames - 2, 0), num_frames))
        smooth_rows = sparse.kron(smooth, sparse.identity(nv)) * config.smoothness_weight
        posture_rows = sparse.kron(sparse.identity(num_frames), sparse.diags(np.where(joint_mask, np.sqrt(config.posture_weight), 0.0)))
        step = np.zeros(nv)
        for _ in range(config.iterations):
            blocks, residuals = [], []
            for t in range(num_frames):
                r, jac = self._frame_rows(current[t], keypoint_targets[t], sole_targets[t])
                blocks.append(sparse.csr_matrix(jac))
                residuals.append(r)
            data_rows = sparse.block_diag(blocks, format="csr")
            # Tangent-space differences to the previous frame and to the reference.
            forward = np.zeros((num_frames - 1, nv))
            for t in range(num_frames - 1):
                mujoco.mj_differentiatePos(model, forward[t], 1.0, current[t], current[t + 1])
            second = (forward[1:] - forward[:-1]).reshape(-1) * config.smoothness_weight
            deviation = np.zeros((num_frames, nv))
            for t in range(num_frames):
                mujoco.mj_differentiatePos(model, deviation[t], 1.0, qpos[t], current[t])
            posture = (deviation * np.where(joint_mask, np.sqrt(config.posture_weight), 0.0)).reshape(-1)
            jacobian = sparse.vstack([data_rows, smooth_rows, posture_rows], format="csc")
            residual = np.concatenate([np.concatenate(residuals), second, posture])
            normal = (jacobian.T @ jacobian + config.damping * sparse.identity(num_frames * nv)).tocsc()
            delta = -spsolve(normal, jacobian.T @ residual).reshape(num_frames, nv)
            for t in range(num_frames):
                step[:] = delta[t]
                mujoco.mj_integratePos(model, current[t], step, 1.0)
                current[t, body.joint_qpos_adr] = np.clip(current[t, body.joint_qpos_adr], low, high)
            if np.abs(delta).max() < 1e-5:
                break
        return current


def centre_of_mass(body: Humanoid, qpos: np.ndarray) -> np.ndarray:
    """(T, 3) whole-body centre of mass."""
    data = body.new_data()
    com_body = int(body.model.body_parentid[body.root_body_id])
    out = np.zeros((len(qpos), 3))
    for t in range(len(qpos)):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(body.model, data)
        mujoco.mj_comPos(body.model, data)
        out[t] = data.subtree_com[com_body]
    return out


def make_ballistic(body: Humanoid, qpos: np.ndarray, labels: np.ndarray, dt_s: float) -> np.ndarray:
    """Shift the root in each flight phase so the centre of mass follows gravity.

    The arc passes through the centre of mass at the last stance frame before take-off and the
    first at landing; horizontally it moves at constant velocity. Stance frames are unchanged.
    """
    out = qpos.copy()
    com = centre_of_mass(body, qpos)
    for start, stop in flight_phases(labels):
        a, b = start - 1, stop  # anchors: stance frames on either side
        times = (np.arange(a, b + 1) - a) * dt_s
        duration = times[-1]
        horizontal = com[a, :2] + np.outer(times / duration, com[b, :2] - com[a, :2])
        vertical_speed = (com[b, 2] - com[a, 2] + 0.5 * GRAVITY_M_S2 * duration**2) / duration
        vertical = com[a, 2] + vertical_speed * times - 0.5 * GRAVITY_M_S2 * times**2
        out[a : b + 1, :3] += np.column_stack([horizontal, vertical]) - com[a : b + 1]
    return out


def smooth_supported_height(body: Humanoid, qpos: np.ndarray, labels: np.ndarray, dt_s: float, frames: int = 3) -> np.ndarray:
    """``qpos`` with the root height of every frame outside a flight replaced by its moving
    average over ``frames`` frames (odd; the clip's first and last frames kept), then the
    flights made ballistic again.

    Why: at a landing the ballistic arc hands the stance frame the whole fall speed, and a
    local fit then stops the body within that one frame (30 m/s^2 upward, a joint at 1.3-1.5x
    its limit); the average hands part of the stop to the frames after it, a start from which
    a fit finds the spread-out landing it could not reach (docs/RESULTS.md, "Smoothed restarts")."""
    if frames < 1 or frames % 2 == 0:
        raise ValueError(f"frames must be a positive odd number, got {frames}")
    half = frames // 2
    airborne = np.zeros(len(qpos), dtype=bool)
    for start, stop in flight_phases(labels):
        airborne[start:stop] = True
    height = qpos[:, 2]
    out = qpos.copy()
    for t in range(half, len(qpos) - half):
        if not airborne[t]:
            out[t, 2] = height[t - half : t + half + 1].mean()
    return make_ballistic(body, out, labels, dt_s)


def flight_acceleration_error(body: Humanoid, qpos: np.ndarray, labels: np.ndarray, dt_s: float) -> float:
    """Worst |a_com - g| (m/s^2) over flight frames (0 when there is no flight)."""
    com = centre_of_mass(body, qpos)
    worst = 0.0
    for start, stop in flight_phases(labels):
        a, b = start - 1, stop
        if b - a >= 2:
            acceleration = np.diff(com[a : b + 1], n=2, axis=0) / dt_s**2
            acceleration[:, 2] += GRAVITY_M_S2
            worst = max(worst, float(np.linalg.norm(acceleration, axis=1).max()))
    return worst


def keypoint_targets(body: Humanoid, qpos: np.ndarray, mocap_keypoints: np.ndarray | None) -> np.ndarray:
    """(T, 18, 3) what the body's keypoints should stay near: the mocap's where it has them,
    the input reference's own elsewhere."""
    from npmp_studio.clips.features import body_positions

    own = body_positions(body, qpos, body.body_ids(list(KEYPOINT_BODY.values())))
    if mocap_keypoints is None:
        return own
    return np.where(np.isfinite(mocap_keypoints), mocap_keypoints, own)


def repair(
    body: Humanoid,
    qpos: np.ndarray,
    labels: np.ndarray,
    dt_s: float,
    config: RepairConfig = RepairConfig(),
    *,
    mocap_keypoints: np.ndarray | None = None,
) -> tuple[np.ndarray, list]:
    """Repaired ``qpos (T, nq)`` (stance soles on the floor and still, flight ballistic) and the
    sole targets it used (for the dynamics-aware optimisation that follows). Keypoints are kept
    near ``mocap_keypoints (T, 18, 3)`` when given, else near the input's own."""
    keypoints = keypoint_targets(body, qpos, mocap_keypoints)
    targets = sole_targets(body, qpos, labels, config)
    out = _TrajectoryIK(body, config).solve(qpos, keypoints, targets)
    if config.ballistic:
        out = make_ballistic(body, out, labels, dt_s)
    return out, targets
