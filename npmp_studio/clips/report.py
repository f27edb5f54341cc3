"""The retarget report of a clip (or of any snippet of it), from its states and keypoint errors."""

from __future__ import annotations

import numpy as np

from npmp_studio.clips.grounding import GroundingConfig, foot_metrics
from npmp_studio.clips.trajectory import RetargetReport
from npmp_studio.humanoid import Humanoid

LIMIT_TOLERANCE_RAD = 1e-3


def _at_limit(body: Humanoid, qpos: np.ndarray, margin_rad: float) -> np.ndarray:
    """(T, 56) True where the keypoints pushed a joint onto its (margin-reduced) limit.

    Joints whose rest angle (0) is itself a limit (clavicle rz, fingers, thumbs, wrists) rest
    there by design and are never counted.
    """
    joints = qpos[:, body.joint_qpos_adr]
    low = body.joint_range_rad[:, 0] + margin_rad + LIMIT_TOLERANCE_RAD
    high = body.joint_range_rad[:, 1] - margin_rad - LIMIT_TOLERANCE_RAD
    counted = (low < 0.0) & (0.0 < high)
    return ((joints <= low) | (joints >= high)) & counted[None, :]


def count_clamped_frames(body: Humanoid, qpos: np.ndarray, margin_rad: float) -> int:
    """Frames in which some joint sits at its (margin-reduced) limit."""
    return int(np.any(_at_limit(body, qpos, margin_rad), axis=1).sum())


def most_clamped_joints(body: Humanoid, qpos: np.ndarray, margin_rad: float, top: int = 3) -> dict[str, float]:
    """The joints most often at their limit, with the share of frames."""
    share = _at_limit(body, qpos, margin_rad).mean(axis=0)
    order = np.argsort(-share)[:top]
    return {body.joint_names[k]: round(float(share[k]), 3) for k in order if share[k] > 0}


def measure(
    body: Humanoid,
    qpos: np.ndarray,
    dt_s: float,
    *,
    keypoint_error_cm: np.ndarray | None,
    limit_margin_rad: float,
    notes: dict,
    grounding: GroundingConfig = GroundingConfig(),
) -> RetargetReport:
    """Report of ``qpos (T, nq)`` given its per-frame, per-keypoint errors ``(T, K)`` (or None)."""
    if keypoint_error_cm is not None and np.isfinite(keypoint_error_cm).any():
        mean_error, max_error = float(np.nanmean(keypoint_error_cm)), float(np.nanmax(keypoint_error_cm))
    else:
        mean_error = max_error = 0.0
    feet = foot_metrics(body, qpos, dt_s, grounding)
    return RetargetReport(
        mean_keypoint_error_cm=round(mean_error, 3),
        max_keypoint_error_cm=round(max_error, 3),
        max_foot_penetration_cm=round(feet.max_penetration_cm, 3),
        foot_skate_cm_per_s=round(feet.skate_cm_per_s, 3),
        clamped_frames=count_clamped_frames(body, qpos, limit_margin_rad),
        notes={
            **notes,
            "limit_margin_rad": limit_margin_rad,
            "stance_fraction": round(feet.stance_fraction, 3),
            "joints_most_at_limit": most_clamped_joints(body, qpos, limit_margin_rad),
        },
    )
