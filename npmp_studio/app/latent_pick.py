"""Which point of the latent map a click means: the trajectory point nearest the click's ray.

A click in viser carries the camera ray (origin and direction in the world), not a hit point:
the map's tracks are lines, which take no clicks, so the map lays a see-through box over them
that does, and the point the user meant is the one the ray passes closest to.

Usage::

    point = nearest_track_point(origin, direction, {"cmu_002_01": track}, max_distance_m=0.05)
    if point is not None:
        session.jump(point.clip, point.step)     # track row = control step of the clip
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

PICK_DISTANCE_M = 0.06
"""A click counts when its ray passes this close to a track point (the map is a 1 m box; its
tracks' points lie a few cm apart, so a miss by half a line's spacing still finds the line)."""


@dataclass(frozen=True)
class TrackPoint:
    clip: str
    step: int
    """Row of the clip's track: its control step (latent z_step)."""
    distance_m: float
    """How far the ray passes from the point."""


def ray_distances(origin: np.ndarray, direction: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) distances (m) of ``points`` (N, 3) from the ray ``origin + t * direction``, t >= 0
    (``origin``, ``direction``: (3,); the direction need not be unit length)."""
    origin = np.asarray(origin, dtype=float)
    direction = np.asarray(direction, dtype=float)
    norm = float(np.linalg.norm(direction))
    if norm == 0.0:
        raise ValueError("a ray needs a non-zero direction")
    direction = direction / norm
    offsets = np.asarray(points, dtype=float).reshape(-1, 3) - origin
    along = np.clip(offsets @ direction, 0.0, None)  # behind the camera: distance to the origin
    return np.linalg.norm(offsets - along[:, None] * direction, axis=1)


def nearest_track_point(
    origin: np.ndarray,
    direction: np.ndarray,
    tracks: Mapping[str, np.ndarray],
    *,
    max_distance_m: float = PICK_DISTANCE_M,
) -> TrackPoint | None:
    """The point of ``tracks`` ({clip: (T, 3)}, in the ray's frame) nearest the ray, or None
    when none passes within ``max_distance_m``. Of two equally near points the one nearer the
    camera wins (it is the one drawn on top)."""
    best: tuple[float, float, str, int] | None = None
    direction_unit = np.asarray(direction, dtype=float) / max(float(np.linalg.norm(direction)), 1e-12)
    for clip, track in tracks.items():
        points = np.asarray(track, dtype=float).reshape(-1, 3)
        if len(points) == 0:
            continue
        distances = ray_distances(origin, direction, points)
        step = int(np.argmin(distances))
        depth = float((points[step] - np.asarray(origin, dtype=float)) @ direction_unit)
        key = (round(float(distances[step]), 9), depth, clip, step)
        if best is None or key[:2] < best[:2]:
            best = key
    if best is None or best[0] > max_distance_m:
        return None
    return TrackPoint(clip=best[2], step=best[3], distance_m=best[0])
