"""Time scaling of a reference: the same motion played slower, for motions too fast for the body.

A run or a jump whose push-offs and landings need more torque than the ankles and knees have,
or more root force than the feet can give, may be feasible a little slower: accelerations scale
with 1 / scale^2, so gravity's share of the load rises and the joint torques fall. The shared
experts notes saw a 1.4x slow-down halve a run's residual force. The stage tries slow-downs only
where the clip misses its targets at its own speed, and reports the scale it kept.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from npmp_studio.clips.trajectory import ReferenceTrajectory


def scaled_frame_count(num_frames: int, scale: float) -> int:
    """Frames of a clip of ``num_frames`` played ``scale`` times slower (same control step)."""
    return int(round((num_frames - 1) * scale)) + 1


def _slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise spherical interpolation of unit quaternions (shortest arc)."""
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot).clip(max=1.0)
    angle = np.arccos(dot)
    small = angle < 1e-6
    sin = np.where(small, 1.0, np.sin(angle))
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * angle) / sin)
    b = np.where(small, w, np.sin(w * angle) / sin)
    out = a * q0 + b * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _interpolate(values: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` (T, ...) at fractional frame ``times``."""
    low = np.floor(times).astype(int).clip(0, len(values) - 1)
    high = (low + 1).clip(max=len(values) - 1)
    w = (times - low).reshape(-1, *([1] * (values.ndim - 1)))
    return (1.0 - w) * values[low] + w * values[high]


def time_scaled(clip: ReferenceTrajectory, scale: float) -> ReferenceTrajectory:
    """``clip`` played ``scale`` times slower (``scale`` > 1) on the same control step.

    Joint angles, root position and the mocap keypoints interpolate linearly, the root
    orientation by slerp; the clip keeps its name and metadata (the stage reports the scale).
    """
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"{clip.name}: time scale must be a positive number, got {scale}")
    if scale == 1.0:
        return clip
    num_frames = scaled_frame_count(clip.num_frames, scale)
    times = np.arange(num_frames) / scale  # in source frames
    times[-1] = min(times[-1], clip.num_frames - 1)
    qpos = _interpolate(clip.qpos, times)
    low = np.floor(times).astype(int).clip(0, clip.num_frames - 1)
    high = (low + 1).clip(max=clip.num_frames - 1)
    qpos[:, 3:7] = _slerp(clip.qpos[low, 3:7], clip.qpos[high, 3:7], (times - low)[:, None])
    keypoints = None if clip.mocap_keypoints_m is None else _interpolate(clip.mocap_keypoints_m, times)
    return dataclasses.replace(clip, qpos=qpos, mocap_keypoints_m=keypoints)
