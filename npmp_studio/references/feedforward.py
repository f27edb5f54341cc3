"""The feed-forward nominal: controls that make the position servos produce the reference's
inverse-dynamics torques, with the actuators' 30 ms filter inverted.

Each actuator is a position servo ``force = kp * (target(act) - q)`` with
``target(act) = (gain * act + bias0) / kp`` and ``kp = -bias1``, limited to its force range; its
activation follows ``act' = (ctrl - act) / tau`` (Euler, 6 physics steps per control step). To
produce torque ``tau_t`` at angle ``q_t`` the servo's target must lead the reference by
``tau_t / kp``; the control that brings the activation there by the end of the step follows
from the filter's closed form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from npmp_studio.humanoid import CONTROL_DT_S, PHYSICS_DT_S, Humanoid


@dataclass(frozen=True)
class FeedForward:
    ctrl: np.ndarray
    """(T, 56) controls in [-1, 1], in the model's actuator order; ``ctrl[t]`` acts during
    control step t (from frame t to t+1)."""
    act0: np.ndarray
    """(56,) actuator activations at frame 0 (what a simulation should start from)."""
    clipped_share: float
    """Share of control values that had to be clipped to [-1, 1]."""


def servo_parameters(body: Humanoid) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(56,) gain, bias0, kp and filter time constant per actuator."""
    model = body.model
    return (model.actuator_gainprm[:, 0].copy(), model.actuator_biasprm[:, 0].copy(),
            -model.actuator_biasprm[:, 1].copy(), model.actuator_dynprm[:, 0].copy())


def filter_retention(body: Humanoid) -> np.ndarray:
    """(56,) share of an activation's distance to its control left after one control step."""
    tau = body.model.actuator_dynprm[:, 0]
    return (1.0 - PHYSICS_DT_S / tau) ** int(round(CONTROL_DT_S / PHYSICS_DT_S))


def activations(body: Humanoid, ctrl: np.ndarray, act0: np.ndarray) -> np.ndarray:
    """(T, 56) activations at each frame when ``ctrl (T, 56)`` is applied from ``act0``."""
    retain = filter_retention(body)
    out = np.zeros_like(ctrl)
    act = act0.copy()
    for t in range(len(ctrl)):
        out[t] = act
        act = ctrl[t] + (act - ctrl[t]) * retain
    return out


def feedforward(body: Humanoid, qpos: np.ndarray, joint_torque_nm: np.ndarray) -> FeedForward:
    """Controls realising ``joint_torque_nm (T, 56)`` (mocap joint order) along ``qpos (T, nq)``."""
    gain, bias0, kp, _ = servo_parameters(body)
    joint_of = body.actuator_joint_index
    angles = qpos[:, body.joint_qpos_adr][:, joint_of]  # (T, 56) actuator order
    torque = joint_torque_nm[:, joint_of]
    limit = body.model.actuator_forcerange[:, 1]
    target = angles + np.clip(torque, -limit, limit) / kp
    wanted_act = (kp * target - bias0) / gain
    retain = filter_retention(body)
    num_frames = len(qpos)
    ctrl = np.zeros((num_frames, len(gain)))
    act = np.clip(wanted_act[0], -1.0, 1.0)
    act0 = act.copy()
    clipped = 0
    for t in range(num_frames):
        goal = wanted_act[min(t + 1, num_frames - 1)]
        raw = (goal - retain * act) / (1.0 - retain)
        clipped += int(np.sum(np.abs(raw) > 1.0))
        ctrl[t] = np.clip(raw, -1.0, 1.0)
        act = ctrl[t] + (act - ctrl[t]) * retain
    return FeedForward(ctrl=ctrl, act0=act0, clipped_share=clipped / ctrl.size)
