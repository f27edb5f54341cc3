"""Dynamics-aware reference optimisation: the smallest change that the body can actually do.

A sparse Gauss-Newton over the whole trajectory, jointly in the states ``q_t`` (tangent-space
updates, ``(T, nv)``) and the contact forces ``lambda_t >= 0`` (friction-pyramid edge magnitudes
at the sole points of the parts labelled in stance). Its residuals, each scaled by the size that
counts as "one unit of wrong":

- root: the root rows of the inverse dynamics minus what the contact forces supply (``root_n``;
  ``flight_root_n`` on frames without stance),
- torque: how far each joint's torque exceeds ``torque_limit_fraction`` of its actuator's limit,
- contact: stance sole points on the floor at their stance-run place (``contact_m``),
- keypoints: the body's keypoints against the input reference (``keypoint_m``),
- smoothness: second differences per frame (``smooth``), and joint posture against the input.

Inverse-dynamics derivatives come from ``mjd_inverseFD`` (d f / d q, d f / d v, d f / d a),
chained through the central-difference velocities and accelerations; the contact Jacobians are
held fixed within an iteration (Gauss-Newton). Each step is accepted by a backtracking line
search on the total cost, and the forces are projected back onto ``lambda >= 0``.
"""

from __future__ import annotations

import copy
import functools
from dataclasses import dataclass

import mujoco
import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve

from npmp_studio.clips.keypoints import KEYPOINT_BODY
from npmp_studio.humanoid import Humanoid
from npmp_studio.references.contacts import point_bottom
from npmp_studio.references.dynamics import _EDGES, joint_force_limits


@dataclass(frozen=True)
class OptimiseConfig:
    iterations: int = 60
    root_n: float = 20.0
    """A residual root force of this many N (or N m) counts as one unit."""
    flight_root_n: float | None = None
    """The root unit on frames with no stance contact (None: ``root_n``). Small makes flights
    ballistic inside the fit, so that ``make_ballistic`` afterwards has (almost) nothing left
    to shift; a large shift there puts an impulse on the landing frame."""
    torque_limit_fraction: float = 1.0
    torque_excess: float = 0.01
    """Torque beyond the limit by this fraction of the limit counts as one unit."""
    contact_m: float = 0.005
    keypoint_m: float = 0.02
    smooth: float = 0.02
    """A second difference of this size (rad or m per frame^2) counts as one unit."""
    posture_rad: float = 0.2
    held_height_m: float | None = None
    """A held sole point (one the fit lets push) higher than this above the floor adds a hinge
    row of unit ``held_height_unit_m`` (None: off). The measurement lets only points within
    ``dynamics.CONTACT_SLACK_M`` (3 cm) of the floor push, while the fit's sole rows (unit
    ``contact_m``) let a point drift up and go on pushing: at a take-off frame the fit trades a
    4 cm lift of the toe for the whole body's weight, which the measurement then finds as root
    force (docs/RESULTS.md, "Held points off the floor")."""
    held_height_unit_m: float = 0.001
    force_regularisation: float = 1e-3
    """Per N of contact force: keeps the fit from pushing with opposing forces."""
    damping: float = 1e-3
    max_damping: float = 1e4
    """The optimiser stops when no step with damping up to this lowers the cost (larger:
    it takes ever shorter steps before it gives up)."""


@functools.lru_cache(maxsize=2)
def _dynamics_model(body: Humanoid) -> mujoco.MjModel:
    """A copy of the model for inverse dynamics: constraints off (contacts come from the fit),
    no noslip (``mjd_inverseFD`` does not support it)."""
    model = copy.deepcopy(body.model)
    model.opt.noslip_iterations = 0
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    return model


@dataclass
class _Problem:
    body: Humanoid
    reference: np.ndarray  # (T, nq) input
    dt_s: float
    keypoint_targets: np.ndarray  # (T, K, 3)
    sole_targets: list  # per frame [(ContactPoint, xyz)]
    stance_points: list  # per frame [ContactPoint] that may carry force
    config: OptimiseConfig
    torque_weights: np.ndarray | None = None  # (T, joints) multipliers of the torque rows; None: all 1
    weigh_root_and_soles: bool = True  # a weighed-up frame's root and sole rows weigh up with its torque rows
    root_weights: np.ndarray | None = None  # (T,) multipliers of the root-wrench rows; None: all 1

    def __post_init__(self):
        self.model = _dynamics_model(self.body)
        self.data = mujoco.MjData(self.model)
        self.nv = self.model.nv
        self.num_frames = len(self.reference)
        self.keypoint_ids = self.body.body_ids(list(KEYPOINT_BODY.values()))
        self.limits = joint_force_limits(self.body)
        self.force_offsets = np.cumsum([0] + [len(p) * _EDGES.shape[1] for p in self.stance_points])
        self.num_forces = int(self.force_offsets[-1])
        self.jacp = np.zeros((3, self.nv))

    # -- finite differences -------------------------------------------------------------
    def _velocities(self, qpos):
        forward = np.zeros((self.num_frames - 1, self.nv))
        for t in range(self.num_frames - 1):
            mujoco.mj_differentiatePos(self.model, forward[t], self.dt_s, qpos[t], qpos[t + 1])
        qvel = np.zeros((self.num_frames, self.nv))
        qvel[1:-1] = 0.5 * (forward[1:] + forward[:-1])
        qvel[0], qvel[-1] = forward[0], forward[-1]
        qacc = np.zeros_like(qvel)
        qacc[1:-1] = (forward[1:] - forward[:-1]) / self.dt_s
        return qvel, qacc, forward

    def _contact_basis(self, t):
        """(nv, C_t) generalised forces of unit edge magnitudes at frame t (data posed at t)."""
        columns = []
        for point in self.stance_points[t]:
            bottom = point_bottom(self.model, self.data, point)
            mujoco.mj_jac(self.model, self.data, self.jacp, None, bottom, int(self.model.geom_bodyid[point.geom]))
            columns.append(self.jacp.T @ _EDGES)
        return np.concatenate(columns, axis=1) if columns else np.zeros((self.nv, 0))

    # -- residuals and Jacobian ----------------------------------------------------------
    def evaluate(self, qpos, forces, with_jacobian):
        config, nv, T = self.config, self.nv, self.num_frames
        qvel, qacc, forward = self._velocities(qpos)
        rows_r, cols_r, vals_r, residual = [], [], [], []
        row = 0

        def add_block(r_count, frame_cols, force_cols=None, force_block=None):
            """Register ``r_count`` residual rows and their Jacobian blocks (per frame, forces)."""
            nonlocal row
            if with_jacobian:
                for frame, matrix in frame_cols:
                    rr, cc = np.nonzero(matrix)
                    rows_r.append(rr + row)
                    cols_r.append(cc + frame * nv)
                    vals_r.append(matrix[rr, cc])
                if force_block is not None and force_block.size:
                    rr, cc = np.nonzero(force_block)
                    rows_r.append(rr + row)
                    cols_r.append(cc + T * nv + force_cols)
                    vals_r.append(force_block[rr, cc])
            row += r_count

        d_dq = np.zeros((nv, nv))
        d_dv = np.zeros((nv, nv))
        d_da = np.zeros((nv, nv))
        dt = self.dt_s
        for t in range(T):
            data = self.data
            data.qpos[:], data.qvel[:], data.qacc[:] = qpos[t], qvel[t], qacc[t]
            mujoco.mj_inverse(self.model, data)
            needed = data.qfrc_inverse.copy()
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(self.model, data)
            lam = forces[self.force_offsets[t] : self.force_offsets[t + 1]]
            basis = self._contact_basis(t)
            interior = 0 < t < T - 1
            if interior:
                if with_jacobian:
                    mujoco.mjd_inverseFD(self.model, data, 1e-6, 0, d_dq, d_dv, d_da, None, None, None, None)
                    jq, jv, ja = d_dq.T, d_dv.T, d_da.T
                    by_frame = {
                        t - 1: -jv / (2 * dt) + ja / dt**2,
                        t: jq - 2 * ja / dt**2,
                        t + 1: jv / (2 * dt) + ja / dt**2,
                    }
                # Root wrench rows.
                supplied = basis @ lam
                root_n = config.root_n if self.stance_points[t] or config.flight_root_n is None else config.flight_root_n
                if self.torque_weights is not None and self.weigh_root_and_soles:
                    # A joint over its limit at t is the root wrench and the joints together: the
                    # measurement's contact forces trade one for the other, so both rows weigh more.
                    root_n = root_n / float(self.torque_weights[t].max())
                if self.root_weights is not None:
                    root_n = root_n / float(self.root_weights[t])
                root = (needed[:6] - supplied[:6]) / root_n
                residual.append(root)
                add_block(6,
                          [(f, m[:6] / root_n) for f, m in by_frame.items()] if with_jacobian else [],
                          self.force_offsets[t], -basis[:6] / root_n if with_jacobian else None)
                # Torque-limit rows (hinge, active where violated).
                torque = needed[6:] - supplied[6:]
                bound = config.torque_limit_fraction * self.limits
                excess = np.abs(torque) - bound
                active = np.flatnonzero(excess > 0)
                if active.size:
                    sign = np.sign(torque[active])[:, None]
                    scale = 1.0 / (config.torque_excess * self.limits[active])[:, None]
                    if self.torque_weights is not None:
                        scale = scale * self.torque_weights[t, active][:, None]
                    residual.append(excess[active] * scale[:, 0])
                    add_block(active.size,
                              [(f, sign * scale * m[6:][active]) for f, m in by_frame.items()] if with_jacobian else [],
                              self.force_offsets[t], -sign * scale * basis[6:][active] if with_jacobian else None)
            # Keypoints and sole points (depend on this frame only).
            kin_res, kin_jac = [], []
            for body_id, target in zip(self.keypoint_ids, self.keypoint_targets[t]):
                if with_jacobian:
                    mujoco.mj_jacBody(self.model, data, self.jacp, None, int(body_id))
                    kin_jac.append(self.jacp / config.keypoint_m)
                kin_res.append((data.xpos[body_id] - target) / config.keypoint_m)
            # A weighed-up frame holds its sole points on the floor as hard: the measurement lets
            # only points within 3 cm of it push, so a held point that drifts up there carries
            # force in the fit and none in the measurement.
            weighed = self.torque_weights is not None and self.weigh_root_and_soles
            contact_m = config.contact_m / float(self.torque_weights[t].max()) if weighed else config.contact_m
            for point, target in self.sole_targets[t]:
                bottom = point_bottom(self.model, data, point)
                if with_jacobian:
                    mujoco.mj_jac(self.model, data, self.jacp, None, bottom, int(self.model.geom_bodyid[point.geom]))
                    kin_jac.append(self.jacp / contact_m)
                kin_res.append((bottom - target) / contact_m)
                if config.held_height_m is not None and bottom[2] > config.held_height_m:
                    if with_jacobian:
                        kin_jac.append(self.jacp[2:3] / config.held_height_unit_m)
                    kin_res.append(np.array([(bottom[2] - config.held_height_m) / config.held_height_unit_m]))
            kin = np.concatenate(kin_res)
            residual.append(kin)
            add_block(kin.size, [(t, np.concatenate(kin_jac))] if with_jacobian else [])
            # Force regularisation.
            if lam.size:
                residual.append(config.force_regularisation * lam)
                add_block(lam.size, [], self.force_offsets[t],
                          config.force_regularisation * np.eye(lam.size) if with_jacobian else None)
        # Smoothness (second differences in the tangent space) and posture.
        second = (forward[1:] - forward[:-1]) * dt / config.smooth  # per frame^2
        for t in range(1, T - 1):
            residual.append(second[t - 1])
            eye = np.eye(nv) / config.smooth
            add_block(nv, [(t - 1, eye), (t, -2 * eye), (t + 1, eye)] if with_jacobian else [])
        deviation = np.zeros(nv)
        for t in range(T):
            mujoco.mj_differentiatePos(self.model, deviation, 1.0, self.reference[t], qpos[t])
            residual.append(deviation[6:] / config.posture_rad)
            add_block(nv - 6, [(t, np.eye(nv)[6:] / config.posture_rad)] if with_jacobian else [])
        r = np.concatenate(residual)
        if not with_jacobian:
            return r, None
        jac = sparse.csr_matrix(
            (np.concatenate(vals_r), (np.concatenate(rows_r), np.concatenate(cols_r))),
            shape=(row, T * nv + self.num_forces),
        )
        return r, jac


def _initial_forces(problem: _Problem, qpos: np.ndarray) -> np.ndarray:
    """Contact forces of the per-frame NNLS fit, as a starting point."""
    from scipy.optimize import nnls

    forces = np.zeros(problem.num_forces)
    qvel, qacc, _ = problem._velocities(qpos)
    for t in range(problem.num_frames):
        if not problem.stance_points[t]:
            continue
        data = problem.data
        data.qpos[:], data.qvel[:], data.qacc[:] = qpos[t], qvel[t], qacc[t]
        mujoco.mj_inverse(problem.model, data)
        mujoco.mj_kinematics(problem.model, data)
        basis = problem._contact_basis(t)
        forces[problem.force_offsets[t] : problem.force_offsets[t + 1]], _ = nnls(basis[:6], data.qfrc_inverse[:6], maxiter=2000)
    return forces


def optimise(
    body: Humanoid,
    qpos: np.ndarray,
    dt_s: float,
    labels: np.ndarray,
    sole_targets: list,
    config: OptimiseConfig = OptimiseConfig(),
    *,
    keypoints: np.ndarray | None = None,
    torque_weights: np.ndarray | None = None,
    weigh_root_and_soles: bool = True,
    root_weights: np.ndarray | None = None,
) -> tuple[np.ndarray, list[float]]:
    """Optimised ``qpos (T, nq)`` and the total cost per iteration. ``keypoints (T, 18, 3)``
    are what the body's keypoints should stay near (default: the input's own).
    ``torque_weights (T, joints)`` multiply the torque-limit residuals frame by frame and joint
    by joint (the minimax polish raises them where a joint stays over its limit), and with
    ``weigh_root_and_soles`` the frame's root-wrench and sole-point rows by its largest weight;
    ``root_weights (T,)`` multiply the root-wrench rows frame by frame (on top of that)."""
    from npmp_studio.references.repair import keypoint_targets

    keypoints = keypoint_targets(body, qpos, keypoints)
    # Force only where a sole point is held on the floor: the points the repair put there.
    stance_points = [[point for point, _ in sole_targets[t]] for t in range(len(qpos))]
    if torque_weights is not None and torque_weights.shape != (len(qpos), body.num_joints):
        raise ValueError(f"torque_weights must be (frames, joints) = ({len(qpos)}, {body.num_joints}), got {torque_weights.shape}")
    if root_weights is not None and root_weights.shape != (len(qpos),):
        raise ValueError(f"root_weights must be (frames,) = ({len(qpos)},), got {root_weights.shape}")
    problem = _Problem(body, qpos.copy(), dt_s, keypoints, sole_targets, stance_points, config, torque_weights,
                       weigh_root_and_soles, root_weights)
    current = qpos.copy()
    forces = _initial_forces(problem, current)
    residual, jac = problem.evaluate(current, forces, True)
    costs = [float(residual @ residual)]
    low, high = body.joint_range_rad[:, 0], body.joint_range_rad[:, 1]
    nv, T = problem.nv, problem.num_frames
    damping = config.damping
    gradient = jac.T @ residual
    hessian = (jac.T @ jac).tocsc()
    for _ in range(config.iterations):
        # Levenberg-Marquardt: raise the damping until a step lowers the cost.
        accepted = False
        while not accepted and damping <= config.max_damping:
            step = -spsolve((hessian + damping * sparse.identity(hessian.shape[0])).tocsc(), gradient)
            trial = current.copy()
            for t in range(T):
                mujoco.mj_integratePos(problem.model, trial[t], step[t * nv : (t + 1) * nv], 1.0)
                trial[t, body.joint_qpos_adr] = np.clip(trial[t, body.joint_qpos_adr], low, high)
            trial_forces = np.maximum(forces + step[T * nv :], 0.0)
            trial_residual, _ = problem.evaluate(trial, trial_forces, False)
            cost = float(trial_residual @ trial_residual)
            if cost < costs[-1]:
                current, forces, accepted = trial, trial_forces, True
                damping = max(damping / 3.0, 1e-6)
            else:
                damping *= 10.0
        if not accepted:
            break
        costs.append(cost)
        residual, jac = problem.evaluate(current, forces, True)
        gradient = jac.T @ residual
        hessian = (jac.T @ jac).tocsc()
        if costs[-2] - costs[-1] < 1e-4 * costs[-2]:
            break
    return current, costs
