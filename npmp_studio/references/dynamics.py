"""Inverse dynamics of a reference with contact forces at its labelled contacts.

Per frame: the generalised force the motion needs (``mj_inverse`` with constraints off, so
passive joint springs and damping are accounted for), then the contact forces, as non-negative
combinations of friction-pyramid edges at the sole points of the parts in stance, that best
supply the root's six components (non-negative least squares). What remains on the root is the
*residual wrench*: force and torque that no contact explains and only a "hand of God" could
give. What the joints must then produce is compared with the actuators' force ranges.

With ``slip_speed_m_s`` a sole point that slips (its material velocity along the floor above
that speed) pushes by Coulomb's sliding friction only: along the normal tilted against its slip
by the friction coefficient, not anywhere in the pyramid. The stage measures without it (static
friction at every stance point); it is the stricter measurement of docs/RESULTS.md, "Sliding
soles".
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.optimize import minimize, nnls

from npmp_studio.clips.features import finite_difference_qvel
from npmp_studio.humanoid import Humanoid
from npmp_studio.references.contacts import PARTS, part_points, point_bottom

FRICTION = 1.0
"""Floor and walker geoms both have sliding friction 1 in the model."""
PYRAMID_EDGES = 4
CONTACT_SLACK_M = 0.03
"""A sole point of a stance part carries force only if it is this close to the floor."""
ROOT_UNIT_N = 20.0
TORQUE_EXCESS_UNIT = 0.03
"""The contact-force fit minimises (root residual / 20 N)^2 plus (torque beyond a joint's limit
/ 3% of that limit)^2: it supports the root, and among the forces that do so about equally well
it takes those that keep every joint within its actuator's range (as the optimiser does)."""
FIT_ITERATIONS = 500


@dataclass(frozen=True)
class DynamicsResult:
    residual_force_n: np.ndarray
    """(T,) norm of the unexplained root force."""
    residual_torque_nm: np.ndarray
    """(T,) norm of the unexplained root torque."""
    joint_torque_nm: np.ndarray
    """(T, 56) torque each actuated joint must produce (CMU mocap joint order)."""
    torque_ratio: np.ndarray
    """(T, 56) |joint torque| / actuator force limit."""
    contact_force_n: np.ndarray
    """(T, 3) total contact force."""

    def summary(self) -> dict[str, float]:
        """Statistics over the interior frames: a clip's first and last frame have no
        acceleration of their own (finite differences need both neighbours)."""
        inner = slice(1, -1) if len(self.residual_force_n) > 2 else slice(None)
        force, torque, ratio = self.residual_force_n[inner], self.residual_torque_nm[inner], self.torque_ratio[inner]
        return {
            "residual_force_mean_n": round(float(force.mean()), 2),
            "residual_force_p90_n": round(float(np.percentile(force, 90)), 2),
            "residual_torque_mean_nm": round(float(torque.mean()), 2),
            "residual_torque_p90_nm": round(float(np.percentile(torque, 90)), 2),
            "frames_over_torque_limit": round(float((ratio > 1.0).any(axis=1).mean()), 4),
            "max_torque_ratio": round(float(ratio.max()), 3),
        }


def joint_force_limits(body: Humanoid) -> np.ndarray:
    """(56,) actuator force limit of each joint in mocap order (gear 1 position servos)."""
    limits = np.zeros(body.num_joints)
    limits[body.actuator_joint_index] = body.model.actuator_forcerange[:, 1] * body.model.actuator_gear[:, 0]
    return limits


def accelerations(body: Humanoid, qpos: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(T, nv) velocities (central differences) and accelerations (second differences).

    Both span only frames t-1..t+1, so an impulse at a contact frame is not smeared into the
    neighbouring flight frames (whose acceleration must be exactly gravity).
    """
    qvel = finite_difference_qvel(body, qpos, dt_s)
    qacc = np.zeros_like(qvel)
    if len(qpos) >= 3:
        forward = np.zeros((len(qpos) - 1, body.nv))
        for t in range(len(qpos) - 1):
            mujoco.mj_differentiatePos(body.model, forward[t], dt_s, qpos[t], qpos[t + 1])
        qacc[1:-1] = (forward[1:] - forward[:-1]) / dt_s
        qacc[0], qacc[-1] = qacc[1], qacc[-2]
    return qvel, qacc


def _pyramid(normal: np.ndarray) -> np.ndarray:
    """(3, E) friction-pyramid edge directions for a horizontal floor."""
    edges = []
    for k in range(PYRAMID_EDGES):
        angle = 2 * np.pi * k / PYRAMID_EDGES
        tangent = np.array([np.cos(angle), np.sin(angle), 0.0])
        edges.append(normal + FRICTION * tangent)
    return np.array(edges).T / np.sqrt(1 + FRICTION**2)


_EDGES = _pyramid(np.array([0.0, 0.0, 1.0]))


def _sliding_direction(slip_velocity: np.ndarray) -> np.ndarray:
    """(3, 1) the one force direction of a sole point slipping at ``slip_velocity (2,)`` along
    the floor: the normal tilted against the slip by the friction coefficient."""
    against = -FRICTION * slip_velocity / np.linalg.norm(slip_velocity)
    direction = np.array([against[0], against[1], 1.0])
    return (direction / np.linalg.norm(direction))[:, None]


def _fit_contact_forces(basis: np.ndarray, needed: np.ndarray, dof_limits: np.ndarray) -> np.ndarray:
    """Edge magnitudes >= 0: root supported, joint torques kept inside their limits.

    Minimises (root residual / ``ROOT_UNIT_N``)^2 plus, per joint, (torque beyond its limit /
    ``TORQUE_EXCESS_UNIT`` of that limit)^2 over non-negative edge magnitudes: a convex
    problem (a squared hinge of an affine map), solved by L-BFGS-B from the root-only
    non-negative least-squares fit. Joints within their limits cost nothing, so the fit is
    free to use whatever forces keep every joint inside its range.
    """
    rows, target = basis[:6] / ROOT_UNIT_N, needed[:6] / ROOT_UNIT_N
    start, _ = nnls(rows, target, maxiter=4000)
    joint_basis, joint_needed = basis[6:], needed[6:]
    scale = 1.0 / (TORQUE_EXCESS_UNIT * dof_limits[6:])

    def cost(weights):
        root = rows @ weights - target
        torque = joint_needed - joint_basis @ weights
        excess = np.maximum(np.abs(torque) - dof_limits[6:], 0.0) * scale
        gradient = 2 * rows.T @ root - 2 * joint_basis.T @ (excess * scale * np.sign(torque))
        return float(root @ root + excess @ excess), gradient

    if cost(start)[0] == float(np.sum((rows @ start - target) ** 2)):
        return start  # every joint already within its limit
    result = minimize(cost, start, jac=True, method="L-BFGS-B", bounds=[(0.0, None)] * len(start),
                      options={"maxiter": FIT_ITERATIONS, "ftol": 1e-12, "gtol": 1e-9})
    return np.maximum(result.x, 0.0)


def inverse_dynamics(
    body: Humanoid,
    qpos: np.ndarray,
    dt_s: float,
    labels: np.ndarray,
    *,
    qvel: np.ndarray | None = None,
    qacc: np.ndarray | None = None,
    slip_speed_m_s: float | None = None,
) -> DynamicsResult:
    """Residual root wrench and joint torques of ``qpos (T, nq)`` with stance ``labels (T, P)``
    (``slip_speed_m_s``: sliding friction at the sole points slipping faster, module doc)."""
    if slip_speed_m_s is not None and not (np.isfinite(slip_speed_m_s) and slip_speed_m_s > 0):
        raise ValueError(f"slip_speed_m_s must be a speed in m/s > 0, got {slip_speed_m_s}")
    model = body.model
    if qvel is None or qacc is None:
        qvel, qacc = accelerations(body, qpos, dt_s)
    saved_flags = model.opt.disableflags
    model.opt.disableflags = saved_flags | int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    data = body.new_data()
    points = {part: part_points(body, part) for part in PARTS}
    limits = joint_force_limits(body)
    dof_limits = np.full(body.nv, np.inf)
    dof_limits[body.joint_dof_adr] = limits
    num_frames = qpos.shape[0]
    residual_force = np.zeros(num_frames)
    residual_torque = np.zeros(num_frames)
    joint_torque = np.zeros((num_frames, body.num_joints))
    contact_force = np.zeros((num_frames, 3))
    jacp = np.zeros((3, body.nv))
    try:
        for t in range(num_frames):
            data.qpos[:], data.qvel[:], data.qacc[:] = qpos[t], qvel[t], qacc[t]
            mujoco.mj_inverse(model, data)
            needed = data.qfrc_inverse.copy()
            columns, forces_dirs = [], []
            for j, part in enumerate(PARTS):
                if not labels[t, j]:
                    continue
                for point in points[part]:
                    bottom = point_bottom(model, data, point)
                    if bottom[2] > CONTACT_SLACK_M:
                        continue
                    mujoco.mj_jac(model, data, jacp, None, bottom, int(model.geom_bodyid[point.geom]))
                    edges = _EDGES
                    if slip_speed_m_s is not None:
                        slip = (jacp @ qvel[t])[:2]  # the material point's velocity along the floor
                        if np.linalg.norm(slip) > slip_speed_m_s:
                            edges = _sliding_direction(slip)
                    columns.append(jacp.T @ edges)  # (nv, E)
                    forces_dirs.append(edges)
            if columns:
                basis = np.concatenate(columns, axis=1)  # (nv, C)
                weights = _fit_contact_forces(basis, needed, dof_limits)
                supplied = basis @ weights
                contact_force[t] = np.concatenate(forces_dirs, axis=1) @ weights
            else:
                supplied = np.zeros(body.nv)
            residual = needed - supplied
            residual_force[t] = np.linalg.norm(residual[:3])
            residual_torque[t] = np.linalg.norm(residual[3:6])
            joint_torque[t] = residual[body.joint_dof_adr]
    finally:
        model.opt.disableflags = saved_flags
    return DynamicsResult(
        residual_force_n=residual_force,
        residual_torque_nm=residual_torque,
        joint_torque_nm=joint_torque,
        torque_ratio=np.abs(joint_torque) / limits[None, :],
        contact_force_n=contact_force,
    )
