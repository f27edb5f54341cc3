"""Why a reference misses the physics targets: the reasons, measured, for every clip that does.

The stage's targets (mean residual root force <= 50 N, no joint over 120% of its actuator's
limit) are per clip; a clip that misses them needs a reason a researcher can act on (a motion
the flat floor cannot carry, an impulse at a landing, one joint at one frame). From the stored
reference (qpos and contact labels of ``assets/references.h5``) this re-runs the stage's inverse
dynamics and attributes:

- the residual root force, summed over frames, to the kind of frame it falls on (the first that
  applies): a body part other than the feet and hands on the floor (knees, seat, back: only
  feet and hands carry force in the stage); no labelled support and no ballistic flight
  (hanging, climbing, clip edges airborne); labelled stance too high to carry force for 3
  frames or more (steps, bars, uneven ground); within a frame of a take-off or landing (impulses
  the frame rate cannot resolve); else stance (the contacts cannot supply it: turns and pushes beyond the
  friction cones);
- torque over 120% to its joints and frames (and whether they sit at a contact switch).

``python -m npmp_studio.references.diagnosis [LIBRARY] [--json OUT] [--slip-speed M_S]`` prints the
table; with ``--slip-speed`` the measurement is the stricter one with sliding friction at the sole
points that slip faster than that (``inverse_dynamics(..., slip_speed_m_s=)``).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import mujoco
import numpy as np

from npmp_studio.atomic import write_json
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.humanoid import Humanoid, load_humanoid
from npmp_studio.references.contacts import PART_BODIES, _runs, track_parts, unsupported_phases
from npmp_studio.references.dynamics import CONTACT_SLACK_M, inverse_dynamics
from npmp_studio.references.quality import FORCE_TARGET_N, TORQUE_RATIO_TARGET

ON_FLOOR_M = 0.03
"""A non-contact body whose lowest surface point is this close to the floor is lying on it."""
REASON_SHARE = 0.2
"""A kind of frame is named as a reason when it holds this share of the residual force."""

FORCE_REASONS = {
    "body_on_floor": "body parts other than feet and hands on the floor (knees, seat, back), which carry no force in the stage",
    "unsupported": "no labelled support and no ballistic flight (hanging, climbing, airborne at the clip's edge)",
    "stance_off_floor": "labelled stance above the floor (steps, bars, uneven ground): the flat floor cannot hold it",
    "contact_switch": "impulses at take-off and landing (within a frame of a contact change)",
    "stance": "in stance: the labelled contacts cannot supply it within their friction cones (fast turns, pushes)",
}


@dataclass(frozen=True)
class Diagnosis:
    clip: str
    category: str
    residual_force_mean_n: float
    max_torque_ratio: float
    force_shares: dict[str, float]
    """Share of the summed residual root force on each kind of frame (``FORCE_REASONS``)."""
    torque_joints: dict[str, int]
    """Joint -> frames over ``TORQUE_RATIO_TARGET`` of its limit (worst first)."""
    torque_frames_over: int
    """Frames with any joint over ``TORQUE_RATIO_TARGET`` of its limit."""
    torque_frames_at_switch: int
    """Of the frames with a joint over the limit, those within a frame of a contact change."""
    reasons: list[str]

    @property
    def meets_targets(self) -> bool:
        return self.residual_force_mean_n <= FORCE_TARGET_N and self.max_torque_ratio <= TORQUE_RATIO_TARGET


def _geom_bottom_z(model: mujoco.MjModel, data: mujoco.MjData, geom: int) -> float:
    """Lowest world z of a sphere, capsule, ellipsoid or box geom (its bounding sphere otherwise)."""
    kind, size = int(model.geom_type[geom]), model.geom_size[geom]
    centre, rotation = data.geom_xpos[geom], data.geom_xmat[geom].reshape(3, 3)
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return float(centre[2] - size[0])
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return float(centre[2] - abs(rotation[2, 2]) * size[1] - size[0])
    if kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return float(centre[2] - np.sqrt(np.sum((rotation[2] * size) ** 2)))
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        return float(centre[2] - np.sum(np.abs(rotation[2]) * size))
    return float(centre[2] - model.geom_rbound[geom])


def bodies_on_floor(body: Humanoid, qpos: np.ndarray) -> np.ndarray:
    """(T,) True where a walker body other than the feet and hands touches the floor."""
    model, data = body.model, body.new_data()
    contact_bodies = set(body.body_ids([name for names in PART_BODIES.values() for name in names]).tolist())
    walker_geoms = [
        g for g in range(model.ngeom)
        if int(model.geom_bodyid[g]) > 0 and int(model.geom_bodyid[g]) not in contact_bodies and model.geom_contype[g] | model.geom_conaffinity[g]
    ]
    lying = np.zeros(len(qpos), dtype=bool)
    for t in range(len(qpos)):
        data.qpos[:] = qpos[t]
        mujoco.mj_kinematics(model, data)
        lying[t] = min(_geom_bottom_z(model, data, g) for g in walker_geoms) < ON_FLOOR_M
    return lying


OFF_FLOOR_MIN_FRAMES = 3
"""Stance held off the floor this long is a step or a bar; shorter, it is a landing's frame."""


def _stance_off_floor(body: Humanoid, qpos: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(T,) True in runs of at least ``OFF_FLOOR_MIN_FRAMES`` where every labelled stance part's
    lowest point is above ``CONTACT_SLACK_M`` (so no contact force can act)."""
    heights = track_parts(body, qpos, 1.0).height_m  # dt only scales speeds, unused here
    stance_heights = np.where(labels, heights, np.inf)
    off = labels.any(axis=1) & (stance_heights.min(axis=1) > CONTACT_SLACK_M)
    long_runs = np.zeros_like(off)
    for start, stop, value in _runs(off):
        long_runs[start:stop] = value and stop - start >= OFF_FLOOR_MIN_FRAMES
    return long_runs


def _near_switch(labels: np.ndarray) -> np.ndarray:
    """(T,) True within one frame of a change in any part's label."""
    change = np.zeros(len(labels), dtype=bool)
    switched = np.flatnonzero((labels[1:] != labels[:-1]).any(axis=1)) + 1
    for t in switched:
        change[max(t - 1, 0) : t + 2] = True
    return change


def frame_kinds(body: Humanoid, qpos: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(T,) the ``FORCE_REASONS`` key each frame's residual force is attributed to (first match
    in the dictionary's order)."""
    unsupported = np.zeros(len(labels), dtype=bool)
    for start, stop in unsupported_phases(labels):
        unsupported[start:stop] = True
    masks = {
        "body_on_floor": bodies_on_floor(body, qpos),
        "unsupported": unsupported,
        "stance_off_floor": _stance_off_floor(body, qpos, labels),
        "contact_switch": _near_switch(labels),
    }
    kinds = np.full(len(labels), "stance", dtype=object)
    for key in reversed(list(masks)):  # earlier keys win
        kinds[masks[key]] = key
    return kinds


def diagnose(body: Humanoid, name: str, category: str, qpos: np.ndarray, labels: np.ndarray, dt_s: float,
             slip_speed_m_s: float | None = None) -> Diagnosis:
    labels = np.asarray(labels, dtype=bool)
    dynamics = inverse_dynamics(body, qpos, dt_s, labels, slip_speed_m_s=slip_speed_m_s)
    summary = dynamics.summary()
    inner = slice(1, -1) if len(qpos) > 2 else slice(None)  # as the stage's summary
    force = dynamics.residual_force_n[inner]
    kinds = frame_kinds(body, qpos, labels)[inner]
    total = float(force.sum())
    shares = {key: round(float(force[kinds == key].sum()) / total, 3) if total > 0 else 0.0 for key in FORCE_REASONS}
    over = dynamics.torque_ratio[inner] > TORQUE_RATIO_TARGET
    counts = over.sum(axis=0)
    torque_joints = {body.joint_names[j]: int(counts[j]) for j in np.argsort(-counts, kind="stable") if counts[j]}
    frames_over = over.any(axis=1)
    at_switch = int((frames_over & _near_switch(labels)[inner]).sum())
    reasons = []
    if summary["residual_force_mean_n"] > FORCE_TARGET_N:
        named = [key for key, share in sorted(shares.items(), key=lambda kv: -kv[1]) if share >= REASON_SHARE]
        reasons += [f"force {shares[key]:.0%}: {FORCE_REASONS[key]}" for key in named]
    if summary["max_torque_ratio"] > TORQUE_RATIO_TARGET:
        worst = ", ".join(f"{joint} ({frames} frame{'s' if frames > 1 else ''})" for joint, frames in list(torque_joints.items())[:3])
        where = f"; {at_switch} of them at a contact change" if at_switch else ""
        reasons.append(
            f"torque: {int(frames_over.sum())} of {len(force)} frames over {TORQUE_RATIO_TARGET:.0%}, max "
            f"{summary['max_torque_ratio']:.2f}x: {worst}{where}"
        )
    return Diagnosis(name, category, summary["residual_force_mean_n"], summary["max_torque_ratio"], shares,
                     torque_joints, int(frames_over.sum()), at_switch, reasons)


def diagnose_library(path: str | Path, clips: list[str] | None = None, only_missing: bool = True,
                     slip_speed_m_s: float | None = None) -> list[Diagnosis]:
    """Diagnoses of a references library's clips (those missing a target, by default)."""
    library = ClipLibrary(path)
    body = load_humanoid()
    results = []
    for name in clips or library.names():
        labels = library.extras(name).get("contacts")
        if labels is None:
            raise ValueError(f"{path}: clip {name!r} has no contact labels (not written by `npmp-studio references`)")
        clip = library.load(name)
        result = diagnose(body, name, clip.info.category, clip.qpos, labels, clip.dt_s, slip_speed_m_s)
        if not (only_missing and result.meets_targets):
            results.append(result)
    return results


def diagnosis_markdown(results: list[Diagnosis], total_clips: int) -> str:
    by_reason = {key: sum(1 for r in results if r.residual_force_mean_n > FORCE_TARGET_N and r.force_shares[key] >= REASON_SHARE)
                 for key in FORCE_REASONS}
    torque_only = [r for r in results if r.residual_force_mean_n <= FORCE_TARGET_N]
    lines = [
        f"- Clips missing the force or torque target: {len(results)} of {total_clips}; "
        f"{len(torque_only)} of them on torque alone (median frames over "
        f"{TORQUE_RATIO_TARGET:.0%}: {int(np.median([r.torque_frames_over for r in torque_only])) if torque_only else 0}).",
        "- Force misses, by the kind of frame holding >= 20% of the residual: "
        + "; ".join(f"{key.replace('_', ' ')} {count}" for key, count in by_reason.items()) + ".",
        "",
        "| clip | category | residual force mean (N) | max torque / limit | reasons |",
        "|---|---|---|---|---|",
    ]
    for r in sorted(results, key=lambda r: r.clip):
        lines.append(f"| {r.clip} | {r.category} | {r.residual_force_mean_n:.0f} | {r.max_torque_ratio:.2f} | {'; '.join(r.reasons)} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m npmp_studio.references.diagnosis", description=__doc__.split("\n\n")[0])
    parser.add_argument("library", nargs="?", default="assets/references.h5", help="references library (npmp-studio references --out)")
    parser.add_argument("--json", type=Path, default=None, help="also write the diagnoses as JSON here")
    parser.add_argument("--clip", nargs="*", default=None, help="only these clips")
    parser.add_argument("--slip-speed", type=float, default=None, metavar="M_S",
                        help="measure with sliding friction at sole points slipping faster than this (m/s, e.g. 0.3)")
    args = parser.parse_args(argv)
    if not Path(args.library).is_file():
        parser.error(f"{args.library}: no such references library")
    if args.slip_speed is not None and not (np.isfinite(args.slip_speed) and args.slip_speed > 0):
        parser.error(f"--slip-speed must be a speed in m/s > 0, got {args.slip_speed}")
    library = ClipLibrary(args.library)
    results = diagnose_library(args.library, args.clip, slip_speed_m_s=args.slip_speed)
    print(diagnosis_markdown(results, len(args.clip or library.names())))
    if args.json is not None:
        write_json(args.json, [asdict(r) for r in results])
    return 0


if __name__ == "__main__":
    sys.exit(main())
