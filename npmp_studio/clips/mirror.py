"""Left/right mirroring of a reference (the paper's bilateral-symmetry augmentation).

The world is reflected across its x-z plane (y -> -y) and the body across its own sagittal
plane, so the result is again a proper humanoid with left and right exchanged. Joint maps and
signs are derived from the model's joint axes, not written by hand: a hinge about axis ``a`` by
``theta``, reflected, is a hinge about the reflected axis by ``-theta``.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np

from npmp_studio.humanoid import Humanoid

WORLD_REFLECTION = np.diag([1.0, -1.0, 1.0])


_CENTRAL_PREFIXES = ("lower", "root")


def _swap_side(name: str) -> str:
    """``lfemurrz`` <-> ``rfemurrz``; central parts (``lowerback``, ``root``, ...) unchanged."""
    if name.startswith(_CENTRAL_PREFIXES):
        return name
    if name.startswith("l"):
        return "r" + name[1:]
    if name.startswith("r"):
        return "l" + name[1:]
    return name


@functools.lru_cache(maxsize=4)
def _mirror_maps(body: Humanoid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(partner index (56,), sign (56,), body-frame reflection (3, 3))."""
    model = body.model
    data = body.new_data()
    mujoco.mj_kinematics(model, data)  # zero pose: the root frame is the world frame
    left = data.xpos[body.body_id("lfemur")] - data.xpos[body.body_id("rfemur")]
    lateral = int(np.argmax(np.abs(left)))
    body_reflection = np.eye(3)
    body_reflection[lateral, lateral] = -1.0
    joint_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "walker/" + n) for n in body.joint_names]
    axes = np.array([data.xaxis[j] for j in joint_ids])
    partner = np.array([body.joint_index(_swap_side(n)) for n in body.joint_names])
    sign = np.zeros(len(joint_ids))
    for k in range(len(joint_ids)):
        reflected = body_reflection @ axes[k]
        alignment = float(axes[partner[k]] @ reflected)
        if abs(abs(alignment) - 1.0) > 1e-6:
            raise ValueError(f"joint {body.joint_names[k]} has no mirror-symmetric partner axis")
        sign[k] = -1.0 if alignment > 0 else 1.0
    return partner, sign, body_reflection


def mirror_qpos(body: Humanoid, qpos: np.ndarray) -> np.ndarray:
    """(T, nq) -> (T, nq) mirrored states; mirroring twice gives the input back."""
    partner, sign, body_reflection = _mirror_maps(body)
    out = qpos.copy()
    out[:, :3] = qpos[:, :3] @ WORLD_REFLECTION
    rotation = np.zeros(9)
    quat = np.zeros(4)
    for t in range(qpos.shape[0]):
        mujoco.mju_quat2Mat(rotation, qpos[t, 3:7])
        mirrored = WORLD_REFLECTION @ rotation.reshape(3, 3) @ body_reflection
        mujoco.mju_mat2Quat(quat, mirrored.reshape(-1))
        out[t, 3:7] = quat
    joints = qpos[:, body.joint_qpos_adr]
    out[:, body.joint_qpos_adr] = sign[None, :] * joints[:, partner]
    low, high = body.joint_range_rad[:, 0], body.joint_range_rad[:, 1]
    out[:, body.joint_qpos_adr] = np.clip(out[:, body.joint_qpos_adr], low, high)
    return out


def mirror_qvel(body: Humanoid, qvel: np.ndarray) -> np.ndarray:
    """(T, nv) -> (T, nv): the velocities of the :func:`mirror_qpos` motion.

    The root's linear velocity is in the world frame (reflected like a position); its angular
    velocity is in the root's own frame, where the body reflection ``B`` acts on a pseudo-vector:
    ``w' = -B w`` (from ``R' = W R B``: ``R'^T dR'/dt = B [w]x B = -[B w]x``, ``det B = -1``).
    Joint velocities map like the joint angles (partner and sign)."""
    partner, sign, body_reflection = _mirror_maps(body)
    out = qvel.copy()
    out[:, :3] = qvel[:, :3] @ WORLD_REFLECTION
    out[:, 3:6] = -qvel[:, 3:6] @ body_reflection
    joint_dofs = body.joint_qpos_adr - 1  # hinge dofs follow the free joint's 6 (qpos has 7)
    out[:, joint_dofs] = sign[None, :] * qvel[:, joint_dofs][:, partner]
    return out


def mirror_controls(body: Humanoid, controls: np.ndarray) -> np.ndarray:
    """(T, nu) -> (T, nu): controls (or actuator activations) of the mirrored motion.

    An actuator is a position servo whose target angle is affine in its control; the mirrored
    control of a joint's actuator is the one whose target is the partner joint's target with
    the mirror's sign. The joint ranges are not exactly symmetric, so a result can fall outside
    [-1, 1]; it is clipped (what the actuator could be asked for)."""
    partner, sign, _ = _mirror_maps(body)
    model = body.model
    gain, bias0, kp = model.actuator_gainprm[:, 0], model.actuator_biasprm[:, 0], -model.actuator_biasprm[:, 1]
    target = (gain[None, :] * controls + bias0[None, :]) / kp[None, :]
    actuator_of_joint = np.empty(body.num_joints, dtype=int)
    actuator_of_joint[body.actuator_joint_index] = np.arange(model.nu)
    joint = body.actuator_joint_index  # the joint each actuator drives
    partner_actuator = actuator_of_joint[partner[joint]]
    mirrored_target = sign[joint][None, :] * target[:, partner_actuator]
    return np.clip((kp[None, :] * mirrored_target - bias0[None, :]) / gain[None, :], -1.0, 1.0)
