"""Contact labels: per foot part (heel, toe) and frame, from height and speed with hysteresis.

One method and one set of thresholds for every clip. A part enters stance when its lowest point
is low *and* slow, stays in stance while it is not clearly high or fast, and stance or swing
runs shorter than a minimum duration are removed (short swings inside stance are filled first,
then short stances dropped).

Heights are measured above a *local floor*: the lowest sole point of either foot within
``floor_window_s`` of the frame. Retargeted clips float or sink by a few centimetres as they go
(their pelvis height and leg proportions are the source's), so a fixed floor at z = 0 misses
stance feet 5 cm up; the local floor follows them, and in flight or on one leg it stays at the
nearby stance foot, so a raised foot still reads as high.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from npmp_studio.humanoid import Humanoid

PARTS: tuple[str, ...] = ("left_heel", "left_toe", "right_heel", "right_toe", "left_hand", "right_hand")
PART_BODIES: dict[str, tuple[str, ...]] = {
    "left_heel": ("lfoot",),
    "left_toe": ("ltoes",),
    "right_heel": ("rfoot",),
    "right_toe": ("rtoes",),
    "left_hand": ("lhand", "lfingers"),
    "right_hand": ("rhand", "rfingers"),
}
"""Feet (heel: the sole capsules, toe: the toe spheres), and hands for cartwheels, crawls and
get-ups, which put their weight on them."""
FOOT_PARTS: tuple[str, ...] = PARTS[:4]


@dataclass(frozen=True)
class ContactConfig:
    enter_height_m: float = 0.025
    """A part may enter stance when its lowest point is below this ..."""
    enter_speed_m_s: float = 0.35
    """... and its horizontal speed below this."""
    exit_height_m: float = 0.05
    """In stance it stays until its lowest point rises above this ..."""
    exit_speed_m_s: float = 0.7
    """... or it moves faster than this (hysteresis)."""
    min_stance_frames: int = 3
    """Stance shorter than this (0.09 s at 0.03 s) is a scuff, not support."""
    min_swing_frames: int = 2
    """A lift shorter than this inside a stance is filled (mocap jitter)."""
    floor_window_s: float = 0.5
    """Half-width of the window whose lowest sole point is the local floor."""
    own_floor_tolerance_m: float = 0.05
    floating_support_m: float | None = None
    """Off (None) by default. Else: inside an unsupported run too long to be a flight, a frame
    whose lowest foot sole is within this height of the floor takes that foot as the support
    (its heel and toe parts within ``FOOT_FLAT_M`` of its lowest point), as in a dance that the
    retarget left floating on raised toes, or a pivot on a sliding foot; the repair then puts
    it on the floor. Higher feet (climbing, hanging) stay unsupported."""
    planted_speed_m_s: float | None = None
    """Off (None) by default. Else: inside a flight (a run with no part in stance, see
    :func:`flight_phases`), a part whose lowest point moves slower than this, for at least
    ``min_stance_frames`` and within ``planted_height_m`` of its local floor, is taken as
    stance. A ballistic body cannot hold a foot still: in 0.1 s of flight it falls 5 cm.
    Such runs are walks and dances whose retarget left the planted foot a few centimetres
    above the other one's floor, above ``enter_height_m``; labelled as flights they were made
    ballistic by the repair. Longer unsupported runs are left alone: split, their pieces would
    be taken as flights."""
    planted_height_m: float = 0.10
    """The highest a planted part may be above its local floor (twice ``exit_height_m``):
    a leg held still higher than this (an arabesque) is not support."""


PLANTED_SPEED_M_S = 0.2
"""``ContactConfig.planted_speed_m_s`` of ``npmp-studio references --planted-feet``: 0.6 cm a
frame. On the shipped clips the still foot of a walk's labelled flight moves at most 0.08-0.15
m/s, the slowest part of a real jump's flight 0.5-7 m/s (docs/RESULTS.md, "Planted feet")."""


@dataclass(frozen=True)
class ContactPoint:
    """A material point at the bottom of one geom: the centre of a sphere or of a capsule end."""

    geom: int
    end: int
    """-1 / +1 for the two ends of a capsule along its axis, 0 for a sphere or ellipsoid."""


def part_points(body: Humanoid, part: str) -> list[ContactPoint]:
    """Every sole point of a part (capsule ends, spheres, ellipsoids)."""
    model = body.model
    body_ids = set(body.body_ids(PART_BODIES[part]).tolist())
    points = []
    for geom in range(model.ngeom):
        if int(model.geom_bodyid[geom]) not in body_ids:
            continue
        kind = int(model.geom_type[geom])
        if kind == int(mujoco.mjtGeom.mjGEOM_CAPSULE):
            points += [ContactPoint(geom, -1), ContactPoint(geom, +1)]
        elif kind in (int(mujoco.mjtGeom.mjGEOM_SPHERE), int(mujoco.mjtGeom.mjGEOM_ELLIPSOID)):
            points.append(ContactPoint(geom, 0))
    return points


def point_centre(model: mujoco.MjModel, data: mujoco.MjData, point: ContactPoint) -> np.ndarray:
    """(3,) world centre of the sphere whose bottom is the contact point."""
    centre = data.geom_xpos[point.geom].copy()
    if point.end:
        axis = data.geom_xmat[point.geom].reshape(3, 3)[:, 2]
        centre += point.end * model.geom_size[point.geom, 1] * axis
    return centre


def point_bottom(model: mujoco.MjModel, data: mujoco.MjData, point: ContactPoint) -> np.ndarray:
    """(3,) world position of the point's lowest surface point."""
    bottom = point_centre(model, data, point)
    if model.geom_type[point.geom] == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        rotation = data.geom_xmat[point.geom].reshape(3, 3)
        shape = rotation @ np.diag(model.geom_size[point.geom] ** 2) @ rotation.T
        return bottom - shape[:, 2] / np.sqrt(shape[2, 2])  # support point along -z
    bottom[2] -= model.geom_size[point.geom, 0]
    return bottom


@dataclass(frozen=True)
class PartTracks:
    """Per part: height of its lowest sole point and that point's horizontal speed."""

    height_m: np.ndarray
    """(T, P) in ``PARTS`` order."""
    speed_m_s: np.ndarray
    """(T, P)."""
    bottoms: dict[str, np.ndarray]
    """part -> (T, P, 3) bottom points of each of its sole points."""


def track_parts(body: Humanoid, qpos: np.ndarray, dt_s: float) -> PartTracks:
    model = body.model
    data = body.new_data()
    num_frames = qpos.shape[0]
    points = {part: part_points(body, part) for part in PARTS}
    centres = {part: np.zeros((num_frames, len(p), 3)) for part, p in points.items()}
    bottoms = {part: np.zeros((num_frames, len(p), 3)) for part, p in points.items()}
    for t in range(num_frames):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        for part, part_list in points.items():
            for k, point in enumerate(part_list):
                centres[part][t, k] = point_centre(model, data, point)
                bottoms[part][t, k] = point_bottom(model, data, point)
    height = np.zeros((num_frames, len(PARTS)))
    speed = np.zeros((num_frames, len(PARTS)))
    for j, part in enumerate(PARTS):
        lowest = np.argmin(bottoms[part][:, :, 2], axis=1)
        height[:, j] = bottoms[part][np.arange(num_frames), lowest, 2]
        velocity = np.gradient(centres[part][:, :, :2], dt_s, axis=0) if num_frames > 1 else np.zeros_like(centres[part][:, :, :2])
        speed[:, j] = np.linalg.norm(velocity[np.arange(num_frames), lowest], axis=-1)
    return PartTracks(height, speed, bottoms)


def _runs(mask: np.ndarray) -> list[tuple[int, int, bool]]:
    """(start, stop, value) runs of a boolean vector."""
    runs, start = [], 0
    for t in range(1, len(mask) + 1):
        if t == len(mask) or mask[t] != mask[start]:
            runs.append((start, t, bool(mask[start])))
            start = t
    return runs


def _hysteresis(height: np.ndarray, speed: np.ndarray, config: ContactConfig) -> np.ndarray:
    stance = np.zeros(len(height), dtype=bool)
    in_stance = False
    for t in range(len(height)):
        if in_stance:
            in_stance = height[t] <= config.exit_height_m and speed[t] <= config.exit_speed_m_s
        else:
            in_stance = height[t] <= config.enter_height_m and speed[t] <= config.enter_speed_m_s
        stance[t] = in_stance
    return stance


def _enforce_durations(stance: np.ndarray, config: ContactConfig) -> np.ndarray:
    stance = stance.copy()
    for start, stop, value in _runs(stance):
        inner = 0 < start and stop < len(stance)
        if not value and inner and stop - start < config.min_swing_frames:
            stance[start:stop] = True
    for start, stop, value in _runs(stance):
        if value and stop - start < config.min_stance_frames:
            stance[start:stop] = False
    return stance


def _window_min(values: np.ndarray, half: int) -> np.ndarray:
    padded = np.pad(values, half, mode="edge")
    return np.array([padded[t : t + 2 * half + 1].min() for t in range(len(values))])


def local_floor(height_m: np.ndarray, dt_s: float, config: ContactConfig) -> np.ndarray:
    """(T, P) the floor each part's height is measured from.

    A part's own lowest point within the window, when that is within ``own_floor_tolerance_m``
    of the lowest point of all parts there (feet of one clip float by different amounts);
    otherwise (a leg or hand held up for the whole window) the lowest point of all parts.
    """
    half = max(1, int(round(config.floor_window_s / dt_s)))
    overall = _window_min(height_m.min(axis=1), half)
    own = np.stack([_window_min(height_m[:, j], half) for j in range(height_m.shape[1])], axis=1)
    return np.where(own - overall[:, None] <= config.own_floor_tolerance_m, own, overall[:, None])


FOOT_FLAT_M = 0.02
"""A foot's heel and toe parts both carry it when within this of each other's height."""


def label_contacts(tracks: PartTracks, dt_s: float, config: ContactConfig = ContactConfig()) -> np.ndarray:
    """(T, P) stance labels in ``PARTS`` order."""
    labels = np.zeros(tracks.height_m.shape, dtype=bool)
    relative = tracks.height_m - local_floor(tracks.height_m, dt_s, config)
    for j in range(len(PARTS)):
        stance = _hysteresis(relative[:, j], tracks.speed_m_s[:, j], config)
        labels[:, j] = _enforce_durations(stance, config)
    if config.planted_speed_m_s is not None:
        labels = _planted_support(tracks, labels, relative, dt_s, config)
    if config.floating_support_m is not None:
        labels = _floating_support(tracks, labels, config)
    return labels


def _planted_support(tracks: PartTracks, labels: np.ndarray, relative_m: np.ndarray, dt_s: float,
                     config: ContactConfig) -> np.ndarray:
    """Labels with the still, low parts of flights taken as stance (``planted_speed_m_s``).

    Each part's added frames are joined to its labels before the minimum durations are applied,
    so a planted stretch next to the part's own stance lengthens it, and an isolated one shorter
    than ``min_stance_frames`` is dropped."""
    labels = labels.copy()
    airborne = np.zeros(len(labels), dtype=bool)
    for start, stop in flight_phases(labels):
        airborne[start:stop] = True
    # Horizontal and vertical: a foot at take-off or landing is slow across the floor, not up.
    rise_m_s = np.gradient(tracks.height_m, dt_s, axis=0) if len(labels) > 1 else np.zeros_like(tracks.height_m)
    speed = np.hypot(tracks.speed_m_s, rise_m_s)
    planted = (speed <= config.planted_speed_m_s) & (relative_m <= config.planted_height_m) & airborne[:, None]
    for j in range(labels.shape[1]):
        if planted[:, j].any():
            labels[:, j] = _enforce_durations(labels[:, j] | planted[:, j], config)
    return labels


def _floating_support(tracks: PartTracks, labels: np.ndarray, config: ContactConfig) -> np.ndarray:
    """Labels with the lowest foot taken as support in unsupported runs (``floating_support_m``)."""
    labels = labels.copy()
    added = np.zeros_like(labels)
    for start, stop in unsupported_phases(labels):
        for t in range(start, stop):
            feet = tracks.height_m[t, :4]  # left heel, left toe, right heel, right toe
            if feet.min() > config.floating_support_m:
                continue
            side = 0 if feet[:2].min() <= feet[2:].min() else 2
            for j in (side, side + 1):
                added[t, j] = feet[j] <= feet.min() + FOOT_FLAT_M
    for j in range(4):
        added[:, j] = _enforce_durations(added[:, j], config)
    return labels | added


MAX_FLIGHT_FRAMES = 20
"""0.6 s: a flight that long already rises 0.44 m; longer "flights" are support the labeller
does not see (hanging from bars, sitting, knees and back on the floor), not ballistic motion."""


def flight_phases(labels: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) frame ranges with no part in stance, strictly inside the clip and at most
    ``MAX_FLIGHT_FRAMES`` long.

    A clip that starts or ends airborne has no take-off or landing to anchor a ballistic arc,
    so those edge runs are not returned; nor are unsupported runs too long to be a flight
    (see :func:`unsupported_phases`).
    """
    airborne = ~labels.any(axis=1)
    return [
        (a, b) for a, b, value in _runs(airborne) if value and a > 0 and b < len(airborne) and b - a <= MAX_FLIGHT_FRAMES
    ]


def unsupported_phases(labels: np.ndarray) -> list[tuple[int, int]]:
    """Runs with no labelled support that are not flights: too long, or at the clip's ends."""
    airborne = ~labels.any(axis=1)
    flights = set(flight_phases(labels))
    return [(a, b) for a, b, value in _runs(airborne) if value and (a, b) not in flights]


@dataclass(frozen=True)
class ContactQuality:
    slide_share: float
    """Share of stance part-frames whose part slides faster than 2 cm/s."""
    float_share: float
    """Share of stance part-frames whose lowest point floats more than 1 cm above the floor."""
    stance_share: float
    flight_frames: int


def contact_quality(tracks: PartTracks, labels: np.ndarray) -> ContactQuality:
    stance = labels.sum()
    if stance == 0:
        return ContactQuality(0.0, 0.0, 0.0, int((~labels.any(axis=1)).sum()))
    slide = ((tracks.speed_m_s > 0.02) & labels).sum() / stance
    floating = ((tracks.height_m > 0.01) & labels).sum() / stance
    return ContactQuality(float(slide), float(floating), float(stance / labels.size), int((~labels.any(axis=1)).sum()))


def timeline(labels: np.ndarray) -> str:
    """One text row per part: ``#`` stance, ``.`` swing (for reports and the app)."""
    return "\n".join(f"{part:>10} " + "".join("#" if v else "." for v in labels[:, j]) for j, part in enumerate(PARTS))
