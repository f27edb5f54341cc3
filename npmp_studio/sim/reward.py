"""dm_control's ``comic`` tracking reward and its termination error, from ``mjData`` directly.

The formula is the one of ``dm_control/locomotion/tasks/reference_pose/rewards.py``
(``comic_reward_fn``) and ``tracking.py`` (``_compute_termination_error``), with the reference
frame ``t`` the walker should be at after the step::

    termination_error = 0.5 * m * mean|ref_body_pos[t] - body_pos| + 0.5 * mean|ref_joints[t] - joints|
    termination       = 1 - termination_error / threshold
    pose = 0.1  * exp(-10  * |com - ref_com|^2)
         + 1.0  * exp(-0.1 * |joints_vel - ref_joints_vel|^2)
         + 0.15 * exp(-40  * |appendages - ref_appendages|^2)
         + 0.65 * exp(-2   * sum_b d(body_quat_b, ref_body_quat_b)^2)
    reward = 0.5 * termination + 0.5 * pose                 (at most 1.45)

with ``d(a, b) = 0.5 * arccos(min(1, 2 <a, b>^2 - 1))`` (dm_control's ``bounded_quat_dist``,
the rotation angle halved, at most pi/2), ``m`` the body error multiplier (1) and the threshold
0.3. The episode fails when ``termination_error > threshold``.

Usage::

    terms = comic_reward(reference, t, com, joints_vel, appendages, body_quats, error, config)
    terms.reward
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from npmp_studio.sim.reference import ReferenceFeatures

TERMINATION_ERROR_THRESHOLD = 0.3
"""dm_control's ``termination_error_threshold`` default."""


@dataclass(frozen=True)
class RewardConfig:
    """The ``comic`` reward's constants (dm_control's values)."""

    termination_error_threshold: float = TERMINATION_ERROR_THRESHOLD
    body_error_multiplier: float = 1.0
    com_weight: float = 0.1
    com_scale: float = 10.0
    joints_velocity_weight: float = 1.0
    joints_velocity_scale: float = 0.1
    appendages_weight: float = 0.15
    appendages_scale: float = 40.0
    body_quaternions_weight: float = 0.65
    body_quaternions_scale: float = 2.0


@dataclass(frozen=True)
class RewardTerms:
    """One step's reward and its channels, each already weighted by 0.5 as dm_control reports them."""

    reward: float
    termination: float
    center_of_mass: float
    joints_velocity: float
    appendages: float
    body_quaternions: float
    termination_error: float

    def channels(self) -> dict[str, float]:
        """dm_control's ``last_reward_channels`` of the ``comic`` reward."""
        return {
            "appendages": self.appendages,
            "body_quaternions": self.body_quaternions,
            "center_of_mass": self.center_of_mass,
            "joints_velocity": self.joints_velocity,
            "termination": self.termination,
        }


def termination_error(
    joints: np.ndarray,
    body_positions: np.ndarray,
    ref_joints: np.ndarray,
    ref_body_positions: np.ndarray,
    body_error_multiplier: float = 1.0,
) -> float:
    """dm_control's termination error.

    Args:
      joints: (56,) hinge angles, mocap order.
      body_positions: (31, 3) tracked body positions (world).
      ref_joints, ref_body_positions: the reference at the same frame.
    """
    # Sums over sizes instead of np.mean: the same numbers, a third of the time.
    error_joints = float(np.abs(ref_joints - joints).sum()) / joints.size
    error_bodies = float(np.abs(ref_body_positions - body_positions).sum()) / body_positions.size
    return 0.5 * body_error_multiplier * error_bodies + 0.5 * error_joints


def bounded_quat_dist_sq(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(B,) squared ``bounded_quat_dist`` of two ``(B, 4)`` quaternion sets (not modified)."""
    dot = np.einsum("...i,...i", source, target)
    norms = np.einsum("...i,...i", source, source) * np.einsum("...i,...i", target, target)
    # (<a, b> / (|a| |b|))^2 without square roots; dm_control normalises first (same to rounding).
    dist = np.minimum(1.0, 2.0 * (dot * dot / norms) - 1.0)
    half_angle = 0.5 * np.arccos(dist)
    return half_angle * half_angle


def _sum_sq(a: np.ndarray, b: np.ndarray) -> float:
    diff = (a - b).ravel()
    return float(diff @ diff)


def comic_reward(
    reference: ReferenceFeatures,
    time_step: int,
    center_of_mass: np.ndarray,
    joints_velocity: np.ndarray,
    appendages: np.ndarray,
    body_quaternions: np.ndarray,
    error: float,
    config: RewardConfig = RewardConfig(),
) -> RewardTerms:
    """The ``comic`` reward of the walker's features against ``reference`` frame ``time_step``.

    Args:
      center_of_mass: (3,) world.
      joints_velocity: (56,) mocap order.
      appendages: (5, 3) relative to the root, root frame.
      body_quaternions: (31, 4) tracked bodies' ``xquat``, unit (as MuJoCo gives them).
      error: :func:`termination_error` of the same state.
    """
    t = time_step
    d_com = _sum_sq(center_of_mass, reference.center_of_mass[t])
    d_jv = _sum_sq(joints_velocity, reference.joints_velocity[t])
    d_app = _sum_sq(appendages, reference.appendages[t])
    # The reference side is normalised once per clip; MuJoCo's xquat is unit already.
    dot = np.einsum("ij,ij->i", body_quaternions, reference.unit_body_quaternions[t])
    angle = np.arccos(np.minimum(1.0, 2.0 * (dot * dot) - 1.0))
    d_quat = 0.25 * float(angle @ angle)
    c = config
    com = c.com_weight * math.exp(-c.com_scale * d_com)
    jv = c.joints_velocity_weight * math.exp(-c.joints_velocity_scale * d_jv)
    app = c.appendages_weight * math.exp(-c.appendages_scale * d_app)
    quat = c.body_quaternions_weight * math.exp(-c.body_quaternions_scale * d_quat)
    termination = 1.0 - error / c.termination_error_threshold
    return RewardTerms(
        reward=0.5 * termination + 0.5 * (com + jv + app + quat),
        termination=0.5 * termination,
        center_of_mass=0.5 * com,
        joints_velocity=0.5 * jv,
        appendages=0.5 * app,
        body_quaternions=0.5 * quat,
        termination_error=error,
    )
