"""Feet on the ground: lowest geom points, height repair, stance labels and the quality metrics.

The lowest point of each geom is exact (support function of the primitive along -z), so
"penetration" here means what MuJoCo's floor contact would see, not a keypoint proxy.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from npmp_studio.humanoid import Humanoid

FOOT_BODIES = {"left": ("lfoot", "ltoes"), "right": ("rfoot", "rtoes")}


@dataclass(frozen=True)
class GroundingConfig:
    percentile_floor: float = 5.0
    """The global height offset puts this percentile of the per-frame lowest point at z = 0
    (robust to a few frames where the source dips through the floor)."""
    stance_height_cm: float = 2.0
    """A foot whose lowest point stays below this height ..."""
    stance_min_frames: int = 3
    """... for at least this many consecutive frames is labelled in stance (for the metrics;
    shorter dips are swing-phase scuffs, not support)."""
    smoothing_frames: int = 5
    """Window of the moving average used when grounding every frame (pelvis height lost)."""


def _geom_bottom_offsets(model: mujoco.MjModel, data: mujoco.MjData, geom_ids: np.ndarray) -> np.ndarray:
    """(G,) how far below its centre each geom reaches along -z in the current pose."""
    out = np.zeros(len(geom_ids))
    for k, g in enumerate(geom_ids):
        size = model.geom_size[g]
        rot = data.geom_xmat[g].reshape(3, 3)
        kind = model.geom_type[g]
        if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
            out[k] = size[0]
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            out[k] = size[1] * abs(rot[2, 2]) + size[0]
        elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            out[k] = float(np.sqrt(np.sum((rot[2, :] * size) ** 2)))
        elif kind == mujoco.mjtGeom.mjGEOM_BOX:
            out[k] = float(np.sum(np.abs(rot[2, :]) * size))
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            out[k] = size[1] * abs(rot[2, 2]) + size[0] * np.sqrt(max(0.0, 1 - rot[2, 2] ** 2))
        else:
            out[k] = 0.0
    return out


def walker_geom_ids(body: Humanoid, body_names: tuple[str, ...] | None = None) -> np.ndarray:
    """Geoms of the walker (all of them, or of the named bodies)."""
    model = body.model
    if body_names is None:
        wanted = set(range(body.root_body_id, model.nbody))
    else:
        wanted = set(body.body_ids(body_names).tolist())
    return np.array([g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in wanted], dtype=int)


def lowest_points(body: Humanoid, qpos: np.ndarray, groups: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per frame, the lowest z of each geom group and the horizontal position of that point.

    Returns ``{group: (T, 3)}`` holding ``(x, y, z)`` of the lowest geom centre's footprint.
    """
    model = body.model
    data = body.new_data()
    out = {name: np.zeros((qpos.shape[0], 3)) for name in groups}
    for t in range(qpos.shape[0]):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(body.model, data)
        for name, geom_ids in groups.items():
            bottoms = data.geom_xpos[geom_ids, 2] - _geom_bottom_offsets(model, data, geom_ids)
            k = int(np.argmin(bottoms))
            out[name][t] = (data.geom_xpos[geom_ids[k], 0], data.geom_xpos[geom_ids[k], 1], bottoms[k])
    return out


def ground(
    body: Humanoid, qpos: np.ndarray, *, every_frame: bool, config: GroundingConfig = GroundingConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Shift the root height so the feet stand on the floor without penetration.

    A global offset first (``percentile_floor`` of the lowest point at 0); then any frame still
    below the floor is lifted just enough. With ``every_frame`` (sources whose pelvis height was
    lost), the smoothed lowest point is put at 0 in every frame instead.

    Returns the new ``qpos (T, nq)`` and the per-frame height offset applied ``(T,)`` in metres.
    """
    everything = {"body": walker_geom_ids(body)}
    lowest = lowest_points(body, qpos, everything)["body"][:, 2]
    if every_frame:
        window = max(1, config.smoothing_frames)
        padded = np.pad(lowest, (window // 2, window - 1 - window // 2), mode="edge")
        offset = -np.convolve(padded, np.ones(window) / window, mode="valid")
    else:
        offset = np.full_like(lowest, -np.percentile(lowest, config.percentile_floor))
    # Exact no-penetration pass: lift whatever is still below the floor.
    offset = offset + np.maximum(0.0, -(lowest + offset))
    grounded = qpos.copy()
    grounded[:, 2] += offset
    return grounded, offset


@dataclass(frozen=True)
class FootMetrics:
    max_penetration_cm: float
    skate_cm_per_s: float
    """Mean horizontal speed of each stance foot's lowest geom (its contact point)."""
    stance_fraction: float


def _geom_tracks(body: Humanoid, qpos: np.ndarray, geom_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, G, 3) geom centres and (T, G) geom bottom heights."""
    data = body.new_data()
    centres = np.zeros((qpos.shape[0], len(geom_ids), 3))
    bottoms = np.zeros((qpos.shape[0], len(geom_ids)))
    for t in range(qpos.shape[0]):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(body.model, data)
        centres[t] = data.geom_xpos[geom_ids]
        bottoms[t] = centres[t, :, 2] - _geom_bottom_offsets(body.model, data, geom_ids)
    return centres, bottoms


def _long_runs(mask: np.ndarray, min_length: int) -> np.ndarray:
    """``mask`` with its True runs shorter than ``min_length`` removed."""
    out = np.zeros_like(mask)
    start = None
    for t, value in enumerate(np.append(mask, False)):
        if value and start is None:
            start = t
        elif not value and start is not None:
            if t - start >= min_length:
                out[start:t] = True
            start = None
    return out


def foot_metrics(body: Humanoid, qpos: np.ndarray, dt_s: float, config: GroundingConfig = GroundingConfig()) -> FootMetrics:
    """Penetration of the whole body below the floor and horizontal foot speed in stance.

    A foot is in stance when its lowest point is below ``stance_height_cm``; its skate speed is
    the horizontal speed of the geom that is lowest (central differences on that geom).
    """
    _, all_bottoms = _geom_tracks(body, qpos, walker_geom_ids(body))
    penetration_cm = max(0.0, -100.0 * float(all_bottoms.min()))
    speeds, stance_count, total = [], 0, 0
    for names in FOOT_BODIES.values():
        centres, bottoms = _geom_tracks(body, qpos, walker_geom_ids(body, names))
        lowest = np.argmin(bottoms, axis=1)
        height = bottoms[np.arange(len(lowest)), lowest]
        in_stance = _long_runs(height < config.stance_height_cm / 100.0, config.stance_min_frames)
        for t in np.flatnonzero(in_stance):
            before, after = max(t - 1, 0), min(t + 1, len(lowest) - 1)
            if after == before:
                continue
            step = centres[after, lowest[t], :2] - centres[before, lowest[t], :2]
            speeds.append(np.linalg.norm(step) / ((after - before) * dt_s))
        stance_count += int(in_stance.sum())
        total += len(in_stance)
    skate = 100.0 * float(np.mean(speeds)) if speeds else 0.0
    return FootMetrics(penetration_cm, skate, stance_count / max(total, 1))
