"""Reference features of a joint-angle trajectory, in dm_control's mocap HDF5 layout.

dm_control's tracking task reads these per clip (``walkers/walker_0/<field>``, each stored as
``(D, T)``). They are computed here with plain mujoco kinematics; a test checks them against
dm_control's own ``reference_pose.utils.get_features`` on the same states.
"""

from __future__ import annotations

import mujoco
import numpy as np

from npmp_studio.humanoid import Humanoid

FEATURE_FIELDS: tuple[str, ...] = (
    "position",
    "quaternion",
    "joints",
    "center_of_mass",
    "end_effectors",
    "velocity",
    "angular_velocity",
    "joints_velocity",
    "appendages",
    "body_positions",
    "body_quaternions",
)
"""The fields of dm_control's ``WalkerPose`` proto, the ones its loader requires."""


def finite_difference_qvel(body: Humanoid, qpos: np.ndarray, dt_s: float) -> np.ndarray:
    """(T, nv) velocities by central differences in the tangent space (one-sided at the ends).

    Root angular velocity is in the root's local frame, as MuJoCo's free-joint ``qvel`` is.
    """
    num_frames = qpos.shape[0]
    qvel = np.zeros((num_frames, body.nv))
    if num_frames < 2:
        return qvel
    step = np.zeros(body.nv)
    forward = np.zeros((num_frames - 1, body.nv))
    for t in range(num_frames - 1):
        mujoco.mj_differentiatePos(body.model, step, dt_s, qpos[t], qpos[t + 1])
        forward[t] = step
    qvel[0] = forward[0]
    qvel[-1] = forward[-1]
    qvel[1:-1] = 0.5 * (forward[:-1] + forward[1:])
    return qvel


def compute_features(
    body: Humanoid, qpos: np.ndarray, dt_s: float, qvel: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Every ``FEATURE_FIELDS`` entry as ``(T, ...)`` arrays.

    Args:
      qpos: (T, nq) states.
      qvel: (T, nv) velocities; by central finite differences of ``qpos`` when not given.

    Returns:
      ``position (T, 3)``, ``quaternion (T, 4)``, ``joints (T, 56)``, ``center_of_mass (T, 3)``,
      ``end_effectors (T, 4, 3)`` and ``appendages (T, 5, 3)`` relative to the root in the root
      frame, ``velocity (T, 3)`` world, ``angular_velocity (T, 3)`` root frame,
      ``joints_velocity (T, 56)``, ``body_positions (T, 31, 3)``, ``body_quaternions (T, 31, 4)``.
    """
    qpos = np.asarray(qpos, dtype=float)
    if qvel is None:
        qvel = finite_difference_qvel(body, qpos, dt_s)
    num_frames = qpos.shape[0]
    data = body.new_data()
    com_body = int(body.model.body_parentid[body.root_body_id])
    num_tracked = len(body.tracking_body_ids)
    out = {
        "center_of_mass": np.zeros((num_frames, 3)),
        "end_effectors": np.zeros((num_frames, len(body.end_effector_ids), 3)),
        "appendages": np.zeros((num_frames, len(body.appendage_ids), 3)),
        "body_positions": np.zeros((num_frames, num_tracked, 3)),
        "body_quaternions": np.zeros((num_frames, num_tracked, 4)),
    }
    for t in range(num_frames):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(body.model, data)
        mujoco.mj_comPos(body.model, data)
        root_pos = data.xpos[body.root_body_id]
        root_mat = data.xmat[body.root_body_id].reshape(3, 3)
        out["center_of_mass"][t] = data.subtree_com[com_body]
        out["end_effectors"][t] = (data.xpos[body.end_effector_ids] - root_pos) @ root_mat
        out["appendages"][t] = (data.xpos[body.appendage_ids] - root_pos) @ root_mat
        out["body_positions"][t] = data.xpos[body.tracking_body_ids]
        out["body_quaternions"][t] = data.xquat[body.tracking_body_ids]
    out["position"] = qpos[:, 0:3].copy()
    out["quaternion"] = qpos[:, 3:7].copy()
    out["joints"] = qpos[:, body.joint_qpos_adr].copy()
    out["velocity"] = qvel[:, 0:3].copy()
    out["angular_velocity"] = qvel[:, 3:6].copy()
    out["joints_velocity"] = qvel[:, body.joint_dof_adr].copy()
    return out


def body_positions(body: Humanoid, qpos: np.ndarray, body_ids: np.ndarray) -> np.ndarray:
    """(T, len(body_ids), 3) world positions of the given bodies for each state of ``qpos``."""
    data = body.new_data()
    out = np.zeros((qpos.shape[0], len(body_ids), 3))
    for t in range(qpos.shape[0]):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(body.model, data)
        out[t] = data.xpos[body_ids]
    return out
