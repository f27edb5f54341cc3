"""Time scaling of a reference: the same motion played slower, for motions too fast for the body.

A run or a jump whose push-offs and landings need more torque than the ankles and knees have,
or more root force than the feet can give, may be feasible a little slower: accelerations scale
with 1 / scale^2, so gravity's share of the load rises and the joint torques fall. The shared
experts notes saw a 1.4x slow-down halve a run's residual force. The stage tries slow-downs only
where the clip misses its targets at its own speed, and reports the scale it kept.

Flights keep their own duration: a ballistic flight played slower would have to rise higher
(its height grows with the square of its duration), so a uniform slow-down makes a jump's
take-off harder, not easier (measured: subject 1's jumps needed 1.3 -> 1.5-1.9x their ankle
limits at 1.2x). Only the supported frames are slowed; the take-off velocity is then built up
over a longer stance.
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


def source_times(num_frames: int, scale: float, keep: np.ndarray | None = None) -> np.ndarray:
    """Fractional source frame of each output frame: intervals between source frames last
    ``scale`` output frames, those touching a ``keep`` frame (flight) one."""
    stretch = np.full(num_frames - 1, float(scale))
    if keep is not None:
        keep = np.asarray(keep, bool)
        stretch[keep[:-1] | keep[1:]] = 1.0
    out_at_source = np.concatenate([[0.0], np.cumsum(stretch)])  # output time of each source frame
    count = int(round(out_at_source[-1])) + 1
    times = np.interp(np.arange(count, dtype=float), out_at_source, np.arange(num_frames, dtype=float))
    times[-1] = num_frames - 1
    return times


def time_scaled(clip: ReferenceTrajectory, scale: float, keep: np.ndarray | None = None) -> ReferenceTrajectory:
    """``clip`` played ``scale`` times slower (``scale`` > 1) on the same control step, except
    around the frames of ``keep`` (T,) (flights), which keep their speed.

    Joint angles, root position and the mocap keypoints interpolate linearly, the root
    orientation by slerp; the clip keeps its name and metadata (the stage reports the scale).
    """
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"{clip.name}: time scale must be a positive number, got {scale}")
    if scale == 1.0:
        return clip
    times = source_times(clip.num_frames, scale, keep)
    qpos = _interpolate(clip.qpos, times)
    low = np.floor(times).astype(int).clip(0, clip.num_frames - 1)
    high = (low + 1).clip(max=clip.num_frames - 1)
    qpos[:, 3:7] = _slerp(clip.qpos[low, 3:7], clip.qpos[high, 3:7], (times - low)[:, None])
    keypoints = None if clip.mocap_keypoints_m is None else _interpolate(clip.mocap_keypoints_m, times)
    return dataclasses.replace(clip, qpos=qpos, mocap_keypoints_m=keypoints)
