"""The references stage over a whole library: label, repair, measure, feed-forward, write.

Per clip the work is deterministic and cached (``<work_dir>/<clip>.npz``, written atomically,
keyed by a digest of the configuration; clear the folder after changing the code), so a killed
run resumes where it stopped; the output library is written once, at the end,
atomically. Its clips carry the repaired ``qpos`` in dm_control's layout plus, under
``<clip>/npmp/``: ``contacts (T, 6)`` stance labels, ``ctrl (T, 56)`` and ``act0 (56,)`` of the
feed-forward nominal; the before/after report is in the clip's retarget report notes under
``"references"``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from npmp_studio.atomic import save_npz
from npmp_studio.clips.features import body_positions
from npmp_studio.clips.keypoints import KEYPOINT_BODY
from npmp_studio.clips.library import ClipLibrary, write_library
from npmp_studio.clips.retarget import keypoint_errors_cm
from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.humanoid import Humanoid, load_humanoid
from npmp_studio.parallel import run_jobs
from npmp_studio.references.contacts import (
    ContactConfig,
    contact_quality,
    flight_phases,
    label_contacts,
    track_parts,
    unsupported_phases,
)
from npmp_studio.references.dynamics import inverse_dynamics
from npmp_studio.references.feedforward import feedforward
from npmp_studio.references.optimise import OptimiseConfig, optimise
from npmp_studio.references.quality import (
    FORCE_TARGET_N,
    KEYPOINT_POLISH_MAX_FLOAT_SHARE,
    KEYPOINT_RISE_TARGET_CM,
    TORQUE_RATIO_TARGET,
    keypoint_rise_cm,
    passes,
)
from npmp_studio.references.repair import (
    RepairConfig,
    flight_acceleration_error,
    keypoint_targets,
    make_ballistic,
    repair,
    smooth_supported_height,
)
from npmp_studio.references.timescale import time_scaled


RETRY_OPTIMISE = (OptimiseConfig(flight_root_n=2.0, max_damping=1e10, iterations=100),)
"""Tried, from the repaired reference again, on a clip the first optimisation leaves missing
the force or torque target: flights held ballistic inside the fit, so that no landing
impulse is added after it, and a wider damping range, so that the fit does not stop at the
first step it cannot take (docs/RESULTS.md, "Retried optimisation")."""

POLISH_OPTIMISE = (
    OptimiseConfig(flight_root_n=2.0, max_damping=1e10, torque_limit_fraction=0.9),
    OptimiseConfig(flight_root_n=2.0, max_damping=1e10, torque_limit_fraction=0.8),
)
"""Tried, in turn, on a clip that still misses after the retries, starting from the kept result
(not from the repair): the same fit asked to keep every joint at 90% (then 80%) of its
actuator's limit. The fits above aim at 100% and end a frame or two at 120-130% on the
clips that miss torque alone; a fit that aims lower from where they ended leaves the rest of
the clip almost as it was (docs/RESULTS.md, "Polishing the near misses")."""

POLISH_MAX_MISS = 2.0
"""Only clips within this factor of the targets are polished (force <= 100 N and every joint
<= 240% of its limit): the others are far from feasible (hanging, uneven ground, acrobatics),
and a local fit from their result does not reach the targets."""

MINIMAX_SETTINGS = OptimiseConfig(flight_root_n=2.0, max_damping=1e10, torque_limit_fraction=0.9)
MINIMAX_OVER = 1.1
"""The minimax polish weighs up the frames and joints the measurement finds above this ratio
of the actuator's limit (a margin under the 1.2 target)."""
MINIMAX_GROWTH = 10.0
"""...by this factor each round, so a joint that stays over its limit weighs ever more."""
MINIMAX_FORCE_OVER_N = 100.0
"""The default of ``ReferenceConfig.minimax_force_over_n`` (``--minimax-force`` without a
value): twice the mean force target."""

KEYPOINT_POLISH = (
    OptimiseConfig(flight_root_n=2.0, max_damping=1e10, keypoint_m=0.01),
    OptimiseConfig(flight_root_n=2.0, max_damping=1e10, keypoint_m=0.005),
    OptimiseConfig(flight_root_n=2.0, max_damping=1e10, keypoint_m=0.01, contact_m=0.0025),
    OptimiseConfig(flight_root_n=2.0, max_damping=1e10, keypoint_m=0.005, contact_m=0.00125),
)
"""Tried, in turn, from the kept result, on a clip that meets the force and torque targets but
whose keypoints moved more than ``KEYPOINT_RISE_TARGET_CM`` further from the mocap: the same
fit with the keypoint unit halved, then quartered (4x, 16x the weight); then both again with
the sole-point unit scaled alike (the first fit's 4:1 ratio of keypoint to sole unit), so the
keypoints cannot lift the stance feet. The repair's stance and smoothness rows pull the
keypoints 1-2 cm off the mocap and the fit at 2 cm a unit leaves much of that where the
residual has room to spare (docs/RESULTS.md, "The keypoint polish"; the last two: "Minimax
rounds after the keypoint polish, applied"). The shipped library's keypoint-polished
references met their criteria at one of the first two, but cmu_005_19_s1 (at the fourth), so
the grounded fits, tried after them, left the others as they were."""

SMOOTHED_RESTART_SETTINGS = OptimiseConfig(flight_root_n=2.0, max_damping=1e10, torque_limit_fraction=0.9)
"""The fit of each smoothed restart: the first polish's (joints asked to stay at 90%)."""
SMOOTHED_HEIGHT_FRAMES = 3
"""The default width (frames) of ``smooth_supported_height``'s moving average in a smoothed
restart (``ReferenceConfig.smoothed_height_frames``)."""

HELD_HEIGHT_M = 0.02
"""With ``--held-on-floor``: every fit keeps the sole points it lets push within this of the
floor (a hinge, ``OptimiseConfig.held_height_m``), inside the measurement's 3 cm gate with a
centimetre to spare (docs/RESULTS.md, "Held points off the floor")."""

MAX_OPTIMISER_DRIFT_CM = 5.0
"""An optimised reference whose keypoints end further than this beyond the repaired one's from
the mocap is rejected, and the repaired one kept."""


@dataclass(frozen=True)
class ReferenceConfig:
    contacts: ContactConfig = ContactConfig()
    repair: RepairConfig = RepairConfig()
    optimise: OptimiseConfig = OptimiseConfig()
    retry_optimise: tuple[OptimiseConfig, ...] = RETRY_OPTIMISE
    """Optimiser settings tried in turn while a clip misses the force or torque target; the
    first that meets both is kept, else the first optimisation's (``()``: no retries)."""
    polish_optimise: tuple[OptimiseConfig, ...] = POLISH_OPTIMISE
    """Optimiser settings tried in turn, from the kept result, while a clip within
    ``polish_max_miss`` of the targets still misses them after the retries; the first that
    meets both is kept (``()``: no polish)."""
    minimax_rounds: int = 0
    """After the polish, on a clip within ``polish_max_miss`` that still misses: rounds of the
    minimax polish (``_polish_minimax``), each weighing up the frames and joints the target
    still finds over the limit (0: off, what the shipped library was built with)."""
    keypoint_polish: tuple[OptimiseConfig, ...] = ()
    """Optimiser settings tried in turn, from the kept result, on a clip that meets the force and
    torque targets with its keypoint error against the mocap risen by more than
    ``KEYPOINT_RISE_TARGET_CM``; the first that meets all three is kept (``()``: off, what the
    shipped library was first built with; ``KEYPOINT_POLISH`` with ``--keypoint-polish``). With
    ``minimax_rounds`` too, a keypoint fit that meets the force and keypoint criteria but misses
    the torque gets that many minimax rounds with its keypoint weight kept (docs/RESULTS.md,
    "Minimax rounds after the keypoint polish")."""
    held_height_m: float | None = None
    """Every fit (first, retries, polishes, minimax and keypoint rounds) holds the sole points
    it lets push within this of the floor (None: off, what the shipped library was first built
    with; ``HELD_HEIGHT_M`` with ``--held-on-floor``). Without it a fit can lift a take-off toe
    3-4 cm while it goes on pushing, a force the measurement does not count."""
    minimax_torque_rows_only: bool = False
    """The minimax rounds weigh up the torque rows of the frames over the limit, not their
    root-wrench and sole-point rows too (False: all three, what the shipped library was first
    built with). The sole rows were weighed so that a pushing point could not drift above the
    measurement's gate, which the held-height hinge now prevents; weighing the root rows with the
    torque ones makes the fit keep the root exact at the joints' cost (deepmimic_run's ankle at
    take-off, docs/RESULTS.md, "Held points off the floor")."""
    polish_from_closest: bool = False
    """Whether a clip is polished is decided on the try (first optimisation or retry) that
    misses the targets least, and the polishes start from the kept try, then from that one;
    the minimax rounds from that one (False: the kept try alone, what the shipped library was
    first built with). A retry that comes close but misses is not kept, so without this a clip
    whose first try is far off (beyond ``polish_max_miss``) is never polished, however close
    its retry came (docs/RESULTS.md, "Held points off the floor")."""
    minimax_force_over_n: float | None = None
    """Newtons: the minimax rounds also weigh up (by ``MINIMAX_GROWTH`` a round) the root-wrench
    rows of the frames whose residual force the measurement finds above this (None: the rounds
    go after the joints only, what the shipped library was first built with). The near misses
    the smoothed restarts left have their joints at or under the limit and 51-75 N of force,
    which rounds aimed at the joints never go after (docs/RESULTS.md, "Force rounds")."""
    smoothed_restarts: int = 0
    """On a clip within ``polish_max_miss`` that still misses after the polishes: up to this
    many restarts, each polishing (at ``SMOOTHED_RESTART_SETTINGS``) the closest fit so far with
    its root height smoothed over its supported frames (``smooth_supported_height``); the
    minimax rounds then start from the closest of all (0: off, what the shipped library was first
    built with). The local fits stop at a landing or take-off frame whose vertical acceleration
    (30 m/s^2 in one frame) needs a joint at 1.3-1.5x its limit, although spreading it over its
    neighbours would not (docs/RESULTS.md, "Smoothed restarts")."""
    smoothed_height_frames: int = SMOOTHED_HEIGHT_FRAMES
    """The width (odd, frames) of the root-height average a smoothed restart starts from: a
    wider one spreads a landing's stop over more of the frames after it."""
    polish_max_miss: float = POLISH_MAX_MISS
    """Only a clip whose kept (or, with ``polish_from_closest``, closest) try misses the targets
    by at most this factor gets the polishes, the smoothed restarts and the minimax rounds. The
    default keeps the far-off clips (hanging, uneven ground, acrobatics) out; a larger one lets
    the force rounds try the clips that miss on force alone by more than twice the target
    (docs/RESULTS.md, "Force rounds beyond twice the targets, and more rounds")."""
    time_scales: tuple[float, ...] = (1.0,)
    """Slow-downs tried in order (1.0 first: the clip's own speed); a clip keeps the first at
    which it meets the force and torque targets, else the one that misses them least. More
    than ``(1.0,)`` changes the clip's duration (``npmp-studio references --time-scale``)."""

    def __post_init__(self) -> None:
        scales = tuple(float(s) for s in self.time_scales)
        if not scales or any(not np.isfinite(s) or s < 1.0 for s in scales):
            raise ValueError(f"time_scales must be numbers >= 1 (1 is the clip's own speed), got {self.time_scales}")
        object.__setattr__(self, "time_scales", scales)
        if self.smoothed_restarts < 0:
            raise ValueError(f"smoothed_restarts must be 0 or more, got {self.smoothed_restarts}")
        if self.minimax_force_over_n is not None and not (np.isfinite(self.minimax_force_over_n) and self.minimax_force_over_n > 0):
            raise ValueError(f"minimax_force_over_n must be a force in newtons > 0, got {self.minimax_force_over_n}")
        if self.smoothed_height_frames < 1 or self.smoothed_height_frames % 2 == 0:
            raise ValueError(f"smoothed_height_frames must be a positive odd number, got {self.smoothed_height_frames}")
        if not (np.isfinite(self.polish_max_miss) and self.polish_max_miss >= 1.0):
            raise ValueError(f"polish_max_miss must be a factor of the targets >= 1, got {self.polish_max_miss}")
        if self.held_height_m is not None and not (0.0 < self.held_height_m < 0.1):
            raise ValueError(f"held_height_m must be a height in metres in (0, 0.1), got {self.held_height_m}")

    def fit(self, settings: OptimiseConfig) -> OptimiseConfig:
        """``settings`` as this stage runs them (with the held-height hinge where it is on)."""
        return settings if self.held_height_m is None else dataclasses.replace(settings, held_height_m=self.held_height_m)

    def digest(self) -> str:
        settings = dataclasses.asdict(self)
        if settings["held_height_m"] is None:  # off: the fits as they were before it existed
            settings = _without_held_height(settings)
        if not settings["minimax_torque_rows_only"]:
            del settings["minimax_torque_rows_only"]  # off: what the stage did before it existed
        force_over_n = settings.pop("minimax_force_over_n")
        if force_over_n is not None:  # off: what the stage did before it existed
            settings["minimax_force"] = [force_over_n, MINIMAX_GROWTH]
        if not settings["polish_from_closest"]:
            del settings["polish_from_closest"]  # off: what the stage did before it existed
        frames = settings.pop("smoothed_height_frames")  # in the restarts' entry (the one it had as a constant)
        if not settings["smoothed_restarts"]:
            del settings["smoothed_restarts"]  # off: what the stage did before it existed
        else:
            settings["smoothed_restart"] = [_without_held_height(dataclasses.asdict(SMOOTHED_RESTART_SETTINGS)),
                                            frames, "from the closest"]
        if settings["time_scales"] == (1.0,):
            # What the stage did before time scaling existed: cached results stay valid.
            del settings["time_scales"]
        if not settings["retry_optimise"]:
            del settings["retry_optimise"]
        if not settings["minimax_rounds"]:
            del settings["minimax_rounds"]  # off: what the stage did before it existed
        else:
            settings["minimax"] = [_without_held_height(dataclasses.asdict(MINIMAX_SETTINGS)), MINIMAX_OVER, MINIMAX_GROWTH, "sole rows weighed", "from the best round"]
        if not settings["keypoint_polish"]:
            del settings["keypoint_polish"]  # off: what the stage did before it existed
        else:
            settings["keypoint_stance_float_max"] = KEYPOINT_POLISH_MAX_FLOAT_SHARE
            if settings.get("minimax_rounds"):
                settings["keypoint_minimax"] = "rounds after a keypoint fit that misses on torque only"
        max_miss = settings.pop("polish_max_miss")
        if not settings["polish_optimise"]:
            del settings["polish_optimise"]  # what the stage did before the polish existed
        if settings.get("polish_optimise") or max_miss != POLISH_MAX_MISS:
            settings["polish_max_miss"] = max_miss  # the default: the constant the digest had
        if settings["contacts"]["planted_speed_m_s"] is None:  # off: the labeller before it existed
            del settings["contacts"]["planted_speed_m_s"], settings["contacts"]["planted_height_m"]
        if settings["contacts"]["floating_support_m"] is None:
            del settings["contacts"]["floating_support_m"]  # the same: off is the old labeller
        else:
            settings["time_scaling"] = "supported frames only"  # flights keep their speed (timescale.py)
        return hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]


def _without_held_height(settings):
    """``settings`` (nested dicts and lists) without the held-height keys of ``OptimiseConfig``
    and ``ReferenceConfig``: off, the digest is the one the stage had before they existed."""
    if isinstance(settings, dict):
        return {k: _without_held_height(v) for k, v in settings.items() if k not in ("held_height_m", "held_height_unit_m")}
    if isinstance(settings, (list, tuple)):
        return type(settings)(_without_held_height(v) for v in settings)
    return settings


@dataclass
class ClipResult:
    qpos: np.ndarray
    contacts: np.ndarray
    ctrl: np.ndarray
    act0: np.ndarray
    report: dict = field(default_factory=dict)


def _measure(body: Humanoid, qpos: np.ndarray, labels: np.ndarray, dt_s: float) -> dict:
    tracks = track_parts(body, qpos, dt_s)
    quality = contact_quality(tracks, labels)
    return {
        **inverse_dynamics(body, qpos, dt_s, labels).summary(),
        "flight_com_acceleration_error_m_s2": round(flight_acceleration_error(body, qpos, labels, dt_s), 2),
        "stance_slide_share": round(quality.slide_share, 3),
        "stance_float_share": round(quality.float_share, 3),
    }


def target_miss(report: dict) -> float:
    """How far a result misses the force and torque targets (<= 1: meets both)."""
    after = report["after"]
    return max(after["residual_force_mean_n"] / FORCE_TARGET_N, after["max_torque_ratio"] / TORQUE_RATIO_TARGET)


def flight_mask(labels: np.ndarray) -> np.ndarray:
    """(T,) True on the frames of a flight phase (which a slow-down leaves at their speed)."""
    mask = np.zeros(len(labels), bool)
    for start, stop in flight_phases(labels):
        mask[start:stop] = True
    return mask


def own_speed_config(config: ReferenceConfig) -> ReferenceConfig:
    """``config`` without time scaling or retries: what the plain stage computes for a clip
    (its own speed, the first optimisation), which both options start from."""
    return dataclasses.replace(config, time_scales=(1.0,), retry_optimise=(), polish_optimise=())


def process_clip(
    clip: ReferenceTrajectory, config: ReferenceConfig = ReferenceConfig(), *, own_speed: ClipResult | None = None
) -> ClipResult:
    """Everything the stage does to one clip: at its own speed, then, while it misses the force
    or torque target, with each of ``config.retry_optimise`` and at each slower
    ``config.time_scales`` in turn. ``own_speed``: the result already computed under
    ``own_speed_config(config)`` (reused as the first try, not recomputed), or a stored
    reference (:func:`stored_first_try`); one stored slowed (its report's ``time_scale`` > 1)
    is the first try at that speed, then only the slower ``config.time_scales`` are tried."""
    body = load_humanoid()
    labels = label_contacts(track_parts(body, clip.qpos, clip.dt_s), clip.dt_s, config.contacts)
    before = _measure(body, clip.qpos, labels, clip.dt_s)
    flights = flight_mask(labels)
    first_scale = float(own_speed.report.get("time_scale", 1.0)) if own_speed is not None else 1.0
    scales = config.time_scales if first_scale == 1.0 else (first_scale, *(s for s in config.time_scales if s > first_scale))
    best: ClipResult | None = None
    tries = []
    for scale in scales:
        timed = time_scaled(clip, scale, flights)
        first = own_speed if scale == first_scale else None
        if first is not None and len(first.qpos) != timed.num_frames:
            raise ValueError(f"clip {clip.name!r}: the stored first try has {len(first.qpos)} frames, the clip slowed "
                             f"{scale:g}x with these contact settings has {timed.num_frames}: not the same clip")
        result = _best_at_speed(body, timed, config, first=first)
        miss = target_miss(result.report)
        tries.append({"time_scale": scale, "residual_force_mean_n": result.report["after"]["residual_force_mean_n"],
                      "max_torque_ratio": result.report["after"]["max_torque_ratio"]})
        if best is None or miss < target_miss(best.report):
            best = dataclasses.replace(result, report={**result.report, "time_scale": scale})
        if miss <= 1.0:
            break
    assert best is not None
    best.report = {**best.report, "before": before}  # at the clip's own speed, whatever speed was kept
    if len(scales) > 1:
        best.report["time_scale_tries"] = tries
    return best


def _best_at_speed(
    body: Humanoid, clip: ReferenceTrajectory, config: ReferenceConfig, *, first: ClipResult | None = None
) -> ClipResult:
    """The first optimisation (``first``, if already computed), then each of
    ``config.retry_optimise`` while the kept result misses the force or torque target. A retry
    replaces the first result only if it meets both targets: a reference that stays
    infeasible is not worth changing (experts may already track it). Every try is in the
    kept result's report. The polishes start from the kept result (and, with
    ``config.polish_from_closest``, from the try that misses the targets least)."""
    best: ClipResult | None = None
    closest: ClipResult | None = None
    tries = []
    for index, settings in enumerate((config.optimise, *config.retry_optimise)):
        if index == 0 and first is not None:
            result = first
        else:
            result = _process_at_speed(body, clip, dataclasses.replace(config, optimise=settings))
        tries.append({"optimiser_try": index, "residual_force_mean_n": result.report["after"]["residual_force_mean_n"],
                      "max_torque_ratio": result.report["after"]["max_torque_ratio"]})
        if best is None or target_miss(result.report) <= 1.0:
            best = dataclasses.replace(result, report={**result.report, "optimiser_try": index})
        if closest is None or target_miss(result.report) < target_miss(closest.report):
            closest = dataclasses.replace(result, report={**result.report, "optimiser_try": index})
        if target_miss(best.report) <= 1.0:
            break
    assert best is not None and closest is not None
    kept = closest if config.polish_from_closest else best
    nearest = kept  # the closest of the tries and polishes (the smoothed restarts start from it)
    if target_miss(kept.report) <= config.polish_max_miss:
        # With polish_from_closest, from the kept try first (the smaller change to a reference
        # experts may track), then from the closest.
        closest_is_kept = closest.report["optimiser_try"] == best.report["optimiser_try"]
        starts = [best, closest] if config.polish_from_closest and not closest_is_kept else [kept]
        for start in starts:
            for index, settings in enumerate(config.polish_optimise):
                if target_miss(best.report) <= 1.0:
                    break
                result = _polish(body, clip, start, config, settings)
                tries.append({"polish_try": index + 1, "residual_force_mean_n": result.report["after"]["residual_force_mean_n"],
                              "max_torque_ratio": result.report["after"]["max_torque_ratio"],
                              **({"polished_try": start.report["optimiser_try"]} if len(starts) > 1 else {})})
                if target_miss(result.report) < target_miss(nearest.report):
                    nearest = dataclasses.replace(result, report={**result.report, "optimiser_try": start.report["optimiser_try"]})
                if target_miss(result.report) <= 1.0:
                    best = dataclasses.replace(result, report={**result.report, "optimiser_try": start.report["optimiser_try"],
                                                               "polish_try": index + 1})
        if target_miss(best.report) > 1.0 and config.smoothed_restarts > 0:
            for round_index in range(1, config.smoothed_restarts + 1):
                result = _polish(body, clip, _smoothed(body, clip, nearest, config.smoothed_height_frames), config,
                                 SMOOTHED_RESTART_SETTINGS)
                tries.append({"smoothed_restart": round_index, "residual_force_mean_n": result.report["after"]["residual_force_mean_n"],
                              "max_torque_ratio": result.report["after"]["max_torque_ratio"]})
                carried = {"optimiser_try": nearest.report["optimiser_try"], "smoothed_restart": round_index}
                if target_miss(result.report) >= target_miss(nearest.report):
                    break  # a restart from the same fit again would be the same fit
                nearest = dataclasses.replace(result, report={**result.report, **carried})
                if target_miss(result.report) <= 1.0:
                    best = nearest
                    break
            kept = nearest  # the minimax rounds start from the closest fit
        if target_miss(best.report) > 1.0 and config.minimax_rounds > 0:
            for round_index, result in enumerate(_polish_minimax(body, clip, kept, config), start=1):
                tries.append({"minimax_round": round_index, "residual_force_mean_n": result.report["after"]["residual_force_mean_n"],
                              "max_torque_ratio": result.report["after"]["max_torque_ratio"]})
                if target_miss(result.report) <= 1.0:
                    restart = {"smoothed_restart": kept.report["smoothed_restart"]} if "smoothed_restart" in kept.report else {}
                    best = dataclasses.replace(result, report={**result.report, "optimiser_try": kept.report["optimiser_try"],
                                                               **restart, "minimax_round": round_index})
                    break
    if config.keypoint_polish and target_miss(best.report) <= 1.0 and keypoint_rise_cm(best.report) > KEYPOINT_RISE_TARGET_CM:
        kept = best
        float_limit = max(KEYPOINT_POLISH_MAX_FLOAT_SHARE, kept.report["after"]["stance_float_share"])

        def grounded(result: ClipResult) -> bool:
            return result.report["after"]["stance_float_share"] <= float_limit

        for index, settings in enumerate(config.keypoint_polish, start=1):
            result = _polish(body, clip, kept, config, settings)
            rise = keypoint_rise_cm(result.report)
            tries.append({"keypoint_polish_try": index, "residual_force_mean_n": result.report["after"]["residual_force_mean_n"],
                          "max_torque_ratio": result.report["after"]["max_torque_ratio"], "keypoint_rise_cm": round(rise, 3),
                          "stance_float_share": result.report["after"]["stance_float_share"]})
            carried = {key: kept.report[key] for key in ("optimiser_try", "polish_try", "smoothed_restart", "minimax_round")
                       if key in kept.report}
            if target_miss(result.report) <= 1.0 and rise <= KEYPOINT_RISE_TARGET_CM and grounded(result):
                best = dataclasses.replace(result, report={**result.report, "optimiser_try": 0, **carried,
                                                           "keypoint_polish_try": index})
                break
            force_ok, _, rise_ok = passes(result.report)
            if config.minimax_rounds > 0 and force_ok and rise_ok:
                # Back to the mocap but a joint over its limit for a frame or two: the minimax
                # rounds go after those frames, the keypoints and sole points weighed as in this fit.
                minimax = dataclasses.replace(MINIMAX_SETTINGS, keypoint_m=settings.keypoint_m, contact_m=settings.contact_m)
                found = None
                for round_index, rounded in enumerate(_polish_minimax(body, clip, result, config, minimax), start=1):
                    rise = keypoint_rise_cm(rounded.report)
                    tries.append({"keypoint_polish_try": index, "keypoint_minimax_round": round_index,
                                  "residual_force_mean_n": rounded.report["after"]["residual_force_mean_n"],
                                  "max_torque_ratio": rounded.report["after"]["max_torque_ratio"], "keypoint_rise_cm": round(rise, 3),
                                  "stance_float_share": rounded.report["after"]["stance_float_share"]})
                    if target_miss(rounded.report) <= 1.0 and rise <= KEYPOINT_RISE_TARGET_CM and grounded(rounded):
                        found = dataclasses.replace(rounded, report={**rounded.report, "optimiser_try": 0, **carried,
                                                                     "keypoint_polish_try": index, "keypoint_minimax_round": round_index})
                        break
                if found is not None:
                    best = found
                    break
    if len(tries) > 1:
        best.report["optimiser_tries"] = tries
    if first is not None:
        # A build from a stored reference (``first_from``) keeps saying so; the kept fit keeps
        # the tries of the build that stored it when it descends from that reference (the first
        # try, or a polish of it), not when it is a retry, which starts from the clip again.
        carried = ("first_try_from", "earlier_build") if best.report.get("optimiser_try", 0) == 0 else ("first_try_from",)
        best.report.update({key: first.report[key] for key in carried if key in first.report})
    return best


def _polish(body: Humanoid, clip: ReferenceTrajectory, kept: ClipResult, config: ReferenceConfig,
            settings: OptimiseConfig) -> ClipResult:
    """``kept`` optimised again from its own frames with ``settings`` (the labels and the
    repair's sole targets of ``clip``), measured as the stage measures."""
    labels = kept.contacts
    mocap = clip.mocap_keypoints_m
    _, targets = repair(body, clip.qpos, labels, clip.dt_s, config.repair, mocap_keypoints=mocap)
    polished, costs = optimise(body, kept.qpos, clip.dt_s, labels, targets, config.fit(settings), keypoints=mocap)
    if config.repair.ballistic:
        polished = make_ballistic(body, polished, labels, clip.dt_s)
    return _finish(body, clip, labels, polished, kept.report["after_repair"], costs, rejected=False)


def _smoothed(body: Humanoid, clip: ReferenceTrajectory, result: ClipResult, frames: int) -> ClipResult:
    """``result`` with its root height averaged over ``frames`` frames on its supported frames,
    as a start for a polish; its report is ``result``'s (``_polish`` takes only the repair's
    measurement from it)."""
    qpos = smooth_supported_height(body, result.qpos, result.contacts, clip.dt_s, frames)
    return dataclasses.replace(result, qpos=qpos)


def _polish_minimax(body: Humanoid, clip: ReferenceTrajectory, kept: ClipResult, config: ReferenceConfig,
                    settings: OptimiseConfig = MINIMAX_SETTINGS):
    """Yield the result of each round of a polish aimed at the worst frame, not the average
    (each round fitted with ``settings`` and the round's torque weights).

    The target counts the largest torque ratio over all frames and joints, while a fit of the
    sum of squared excesses lowers the excess on average and may move it to another frame
    (docs/RESULTS.md, "Polishing the near misses"). Each round multiplies by
    ``MINIMAX_GROWTH`` the weights of the frames and joints that the measurement finds above
    ``MINIMAX_OVER`` (with the root wrench and sole-point rows of those frames: the measurement's
    contact forces trade root and joints, and only points on the floor push), and fits again
    from the best round's result so far (a worse round is not built on); a frame that ever went
    over keeps its weight, so the excess cannot move back to it (iteratively reweighted least squares
    towards the minimax)."""
    labels = kept.contacts
    mocap = clip.mocap_keypoints_m
    _, targets = repair(body, clip.qpos, labels, clip.dt_s, config.repair, mocap_keypoints=mocap)
    latest = best = kept.qpos
    best_miss = target_miss(kept.report)
    weights = np.ones((len(best), body.num_joints))
    force_over_n = config.minimax_force_over_n
    root_weights = None if force_over_n is None else np.ones(len(best))
    for _ in range(config.minimax_rounds):
        measured = inverse_dynamics(body, latest, clip.dt_s, labels)
        over = measured.torque_ratio > MINIMAX_OVER
        over[[0, -1]] = False  # the edge frames have no acceleration of their own; not measured
        heavy = measured.residual_force_n > (np.inf if force_over_n is None else force_over_n)
        heavy[[0, -1]] = False
        if not over.any() and not heavy.any():
            return
        weights[over] *= MINIMAX_GROWTH
        if root_weights is not None:
            root_weights[heavy] *= MINIMAX_GROWTH
        # From the best round so far: a round that missed by more is not built on, but the
        # frames it put over the limit keep their weight.
        latest, costs = optimise(body, best, clip.dt_s, labels, targets, config.fit(settings), keypoints=mocap,
                                 torque_weights=weights, weigh_root_and_soles=not config.minimax_torque_rows_only,
                                 root_weights=root_weights)
        if config.repair.ballistic:
            latest = make_ballistic(body, latest, labels, clip.dt_s)
        result = _finish(body, clip, labels, latest, kept.report["after_repair"], costs, rejected=False)
        if target_miss(result.report) < best_miss:
            best, best_miss = latest, target_miss(result.report)
        yield result


def _process_at_speed(body: Humanoid, clip: ReferenceTrajectory, config: ReferenceConfig) -> ClipResult:
    """Label, repair, optimise, measure and feed-forward one clip as it is timed."""
    labels = label_contacts(track_parts(body, clip.qpos, clip.dt_s), clip.dt_s, config.contacts)
    mocap = clip.mocap_keypoints_m
    repaired, targets = repair(body, clip.qpos, labels, clip.dt_s, config.repair, mocap_keypoints=mocap)
    repaired_measure = _measure(body, repaired, labels, clip.dt_s)
    optimised, costs = optimise(body, repaired, clip.dt_s, labels, targets, config.fit(config.optimise), keypoints=mocap)
    if config.repair.ballistic:  # the optimiser trades flight residual against the rest: make it exact
        optimised = make_ballistic(body, optimised, labels, clip.dt_s)
    # Motions the flat floor cannot carry (hanging from bars, uneven terrain) have no nearby
    # feasible trajectory; the optimiser then drags the body far from the mocap. Keep the
    # repaired reference there, and say so.
    reference_keypoints = keypoint_targets(body, clip.qpos, mocap)
    drift_cm = lambda q: float(np.nanmean(keypoint_errors_cm(body, q, reference_keypoints)))  # noqa: E731
    fallback = drift_cm(optimised) > MAX_OPTIMISER_DRIFT_CM + drift_cm(repaired)
    return _finish(body, clip, labels, repaired if fallback else optimised, repaired_measure, costs, rejected=fallback)


def _finish(body: Humanoid, clip: ReferenceTrajectory, labels: np.ndarray, qpos: np.ndarray, repaired_measure: dict,
            costs: list[float], *, rejected: bool) -> ClipResult:
    """The stage's result for the reference ``qpos`` of ``clip``: its feed-forward and report."""
    mocap = clip.mocap_keypoints_m
    dynamics = inverse_dynamics(body, qpos, clip.dt_s, labels)
    nominal = feedforward(body, qpos, dynamics.joint_torque_nm)
    keypoint_ids = body.body_ids(list(KEYPOINT_BODY.values()))
    moved_cm = 100 * np.linalg.norm(
        body_positions(body, qpos, keypoint_ids) - body_positions(body, clip.qpos, keypoint_ids), axis=-1
    )
    if mocap is not None:
        error_before = float(np.nanmean(keypoint_errors_cm(body, clip.qpos, mocap)))
        error_after = float(np.nanmean(keypoint_errors_cm(body, qpos, mocap)))
    else:
        error_before = error_after = None
    report = {
        "after_repair": repaired_measure,
        "optimiser_cost": [round(costs[0], 1), round(costs[-1], 1)],
        "optimiser_iterations": len(costs) - 1,
        "optimiser_rejected": bool(rejected),
        "after": {**_measure(body, qpos, labels, clip.dt_s), "feedforward_clipped_share": round(nominal.clipped_share, 4)},
        "keypoint_displacement_cm_mean": round(float(moved_cm.mean()), 3),
        "keypoint_error_vs_mocap_cm_before": None if error_before is None else round(error_before, 3),
        "keypoint_error_vs_mocap_cm_after": None if error_after is None else round(error_after, 3),
        "flight_frames": int(sum(b - a for a, b in flight_phases(labels))),
        "unsupported_frames": int(sum(b - a for a, b in unsupported_phases(labels))),
    }
    return ClipResult(qpos=qpos, contacts=labels, ctrl=nominal.ctrl, act0=nominal.act0, report=report)


def _save(path: Path, result: ClipResult, digest: str) -> None:
    save_npz(path, qpos=result.qpos, contacts=result.contacts, ctrl=result.ctrl, act0=result.act0,
             report=json.dumps(result.report), digest=digest)


def _load(path: Path, digest: str) -> ClipResult | None:
    if not path.is_file():
        return None
    with np.load(path) as data:
        if str(data["digest"]) != digest:
            return None
        return ClipResult(qpos=data["qpos"], contacts=data["contacts"], ctrl=data["ctrl"], act0=data["act0"],
                          report=json.loads(str(data["report"])))


def _cache_path(work_dir: Path, name: str, config: ReferenceConfig) -> Path:
    """``<clip>.npz`` for the shipped settings' first optimisation (what every setting of
    retries and time scales starts from); any other result (retried, time-scaled, other
    contact settings) beside it, named by its settings, so that it replaces nothing."""
    if config.digest() == own_speed_config(ReferenceConfig()).digest():
        return work_dir / f"{name}.npz"
    return work_dir / f"{name}.{config.digest()}.npz"


EARLIER_BUILD_KEYS = ("optimiser_try", "optimiser_tries", "polish_try", "minimax_round", "smoothed_restart", "keypoint_polish_try",
                      "keypoint_minimax_round", "first_try_from", "earlier_build")
"""What a stored reference's report says of the build that made it (kept as ``earlier_build``
when a later build starts from it)."""


def stored_first_try(references_path: str | Path, name: str, clip: ReferenceTrajectory) -> ClipResult:
    """The reference an earlier run of the stage stored for ``name`` in ``references_path``, as
    this run's first try: its frames, labels and feed-forward as they are, its report's
    "after" measured again by this version's measurement.

    Why: the optimisation is deterministic on one machine, but another MuJoCo, SciPy or BLAS
    build takes it down another path (on the shipped library, joint angles moved by up to
    0.6 rad). Experts track the stored references, so an update that only retries the clips
    that miss must leave the others exactly as they are."""
    path = Path(references_path)
    stored, extras, notes = _stored_reference(path, name, clip)
    labels = extras["contacts"].astype(bool)
    report = {k: v for k, v in notes.items() if k not in ("before", "time_scale", "time_scale_tries", *EARLIER_BUILD_KEYS)}
    if notes.get("time_scale", 1.0) != 1.0:
        report["time_scale"] = notes["time_scale"]  # a slowed reference is the first try at its speed
    clipped = notes["after"].get("feedforward_clipped_share")
    report["after"] = {**_measure(load_humanoid(), stored.qpos, labels, stored.dt_s), "feedforward_clipped_share": clipped}
    report["first_try_from"] = path.name
    # How the stored reference was made (its retries and polishes), which this build's tries
    # start from: the quality table counts them (references.quality).
    earlier = {k: notes[k] for k in EARLIER_BUILD_KEYS if k in notes}
    if earlier:
        report["earlier_build"] = earlier
    return ClipResult(qpos=stored.qpos, contacts=labels, ctrl=extras["ctrl"].astype(float), act0=extras["act0"].astype(float),
                      report=report)


def _stored_reference(path: Path, name: str, clip: ReferenceTrajectory):
    """``name``'s stored reference, extras and stage report in ``path``, checked to be the
    stage's output for ``clip`` (at its own speed, or slowed: longer)."""
    library = ClipLibrary(path)
    if name not in library.names():
        raise ValueError(f"{path}: has no clip {name!r} to take the first try from")
    stored, extras = library.load(name), library.extras(name)
    notes = stored.info.report.notes.get("references") if stored.info.report else None
    if notes is None or "contacts" not in extras:
        raise ValueError(f"{path}: clip {name!r} has no references-stage output (run `npmp-studio references` on it first)")
    scale = notes.get("time_scale", 1.0)
    # A slowed reference is longer than its clip (the exact count, which depends on the
    # clip's flights, is checked where it is slowed again: process_clip).
    frames_match = stored.num_frames == clip.num_frames if scale == 1.0 else stored.num_frames > clip.num_frames
    if not frames_match or abs(stored.dt_s - clip.dt_s) > 1e-9:
        raise ValueError(f"{path}: clip {name!r} has {stored.num_frames} frames of {stored.dt_s:.4f} s (time scale "
                         f"{scale}), the input has {clip.num_frames} of {clip.dt_s:.4f} s at its "
                         "own speed: not the same clip")
    return stored, extras, notes


def _first_try_digest(config: ReferenceConfig, references_path: str | Path, name: str) -> str:
    """The cache digest of a clip whose first try comes from a stored library: the settings
    and the stored reference's frames (a changed stored reference is another result)."""
    qpos = ClipLibrary(references_path).load(name).qpos
    digest = hashlib.sha1(config.digest().encode())
    digest.update(np.ascontiguousarray(qpos, dtype=np.float32).tobytes())
    return digest.hexdigest()[:12]


def _work(job: tuple[str, str, str, ReferenceConfig, str | None]) -> str:
    """One clip in a worker process (cached result written atomically)."""
    library_path, name, work_dir, config, first_from = job
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    clip = ClipLibrary(library_path).load(name)
    own = own_speed_config(config)
    own_speed = None
    if first_from is not None:
        own_speed = stored_first_try(first_from, name, clip)
        result = process_clip(clip, config, own_speed=own_speed)
        digest = _first_try_digest(config, first_from, name)
        _save(Path(work_dir) / f"{name}.{digest}.npz", result, digest)
        return name
    if config.time_scales[0] == 1.0 and own != config:
        # The first optimisation at the clip's own speed, cached on its own: every setting of
        # retries and time scales starts from it, so none of them computes it twice.
        own_path = _cache_path(Path(work_dir), name, own)
        own_speed = _load(own_path, own.digest())
        if own_speed is None:
            own_speed = process_clip(clip, own)
            _save(own_path, own_speed, own.digest())
    result = process_clip(clip, config, own_speed=own_speed)
    _save(_cache_path(Path(work_dir), name, config), result, config.digest())
    return name


def build_references(
    library_path: str | Path,
    out_path: str | Path,
    *,
    work_dir: str | Path,
    config: ReferenceConfig = ReferenceConfig(),
    names: list[str] | None = None,
    workers: int = 1,
    progress: bool = True,
    first_from: str | Path | None = None,
    merge: bool = False,
) -> dict[str, dict]:
    """Run the stage on every clip (or ``names``); returns ``{clip: report}``. ``first_from``:
    a references library an earlier run wrote; each clip's first try is its stored reference
    (re-measured, see :func:`stored_first_try`) instead of a new optimisation, so only the
    clips that miss the targets are optimised again (and change only if a retry or a slower
    speed meets them). ``merge``: the clips made replace those of the same name in an existing
    ``out_path``, whose other clips stay as they are (else ``out_path`` holds these clips only).
    A clip made with ``config.contacts.floating_support_m``, ``planted_speed_m_s`` or
    ``config.held_height_m`` set says so in its report."""
    library = ClipLibrary(library_path)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    names = list(names or library.names())
    if first_from is not None:
        if not Path(first_from).is_file():
            raise ValueError(f"{first_from}: no such references library to take the first tries from")
        missing = sorted(set(names) - set(ClipLibrary(first_from).names()))
        if missing:
            raise ValueError(f"{first_from}: has no clips {missing} to take the first tries from")
        for name in names:
            _stored_reference(Path(first_from), name, library.load(name))  # fails here, not in a worker
        digests = {n: _first_try_digest(config, first_from, n) for n in names}
        paths = {n: work_dir / f"{n}.{digests[n]}.npz" for n in names}
    else:
        digests = {n: config.digest() for n in names}
        paths = {n: _cache_path(work_dir, n, config) for n in names}
    todo = [n for n in names if _load(paths[n], digests[n]) is None]
    jobs = [(str(library.path), n, str(work_dir), config, None if first_from is None else str(first_from)) for n in todo]
    run_jobs(_work, jobs, workers=workers, desc="references", progress=progress)
    clips, extras, reports = [], {}, {}
    for name in names:
        clip = library.load(name)
        result = _load(paths[name], digests[name])
        if config.contacts.floating_support_m is not None:  # the clip's labels took raised support as stance
            result = dataclasses.replace(result, report={**result.report, "floating_support_m": config.contacts.floating_support_m})
        if config.contacts.planted_speed_m_s is not None:  # still feet in flights taken as stance
            result = dataclasses.replace(result, report={**result.report, "planted_speed_m_s": config.contacts.planted_speed_m_s})
        if config.held_height_m is not None:  # fitted with pushing sole points held near the floor
            result = dataclasses.replace(result, report={**result.report, "held_height_m": config.held_height_m})
        if config.polish_max_miss != POLISH_MAX_MISS and any(key in result.report for key in ("polish_try", "smoothed_restart", "minimax_round")):
            # kept from a polish that the default gate would not have run on this clip
            result = dataclasses.replace(result, report={**result.report, "polish_max_miss": config.polish_max_miss})
        if config.minimax_force_over_n is not None and (result.report.get("minimax_round") or result.report.get("keypoint_minimax_round")):
            # kept from a minimax round that weighed up the root rows of the frames over this force
            result = dataclasses.replace(result, report={**result.report, "minimax_force_over_n": config.minimax_force_over_n})
        report = clip.info.report
        notes = {**(report.notes if report else {}), "references": result.report}
        new_report = dataclasses.replace(report, notes=notes) if report else None
        # A slowed clip's mocap keypoints slow with it (recomputed: the resampling is deterministic).
        scale = float(result.report.get("time_scale", 1.0))
        flights = None
        if scale != 1.0:
            body = load_humanoid()
            flights = flight_mask(label_contacts(track_parts(body, clip.qpos, clip.dt_s), clip.dt_s, config.contacts))
        timed = time_scaled(clip, scale, flights)
        clips.append(dataclasses.replace(timed, qpos=result.qpos).with_info(report=new_report))
        extras[name] = {"contacts": result.contacts.astype(np.uint8), "ctrl": result.ctrl.astype(np.float32),
                        "act0": result.act0.astype(np.float32)}
        reports[name] = result.report
    write_library(out_path, clips, append=merge, extras=extras)
    return reports
