"""Probe (issue 3): a clip's expert rebuilt from an MPC run with another horizon (or other
``ILQRConfig`` settings), against the shipped expert, the same feedback-weight selection
(``experts.tuning``) on the same seeds.

    OPENBLAS_NUM_THREADS=1 python bench/mpc_horizon.py OUT.json HORIZON CLIP [CLIP ...] [--set FIELD=VALUE ...]   # resumable

The nominal goes to ``runs/mpc_horizon/<horizon>[_FIELD=VALUE...]/<clip>.npz`` (not the shipped
folder; the MPC's record beside it, ``<clip>.mpc.json``, so that a probe killed after its MPC run
starts again at the tuning), e.g. ``--set swing_clearance=1000 swing_clearance_margin=0.03``. ``--fresh-seed S``
also runs the shipped expert and the new one (its kept law) on 40 fresh seeds from S at both
noise levels (added to results that lack it; ``--fresh-rollouts`` of them). ``--tie-break N``:
the tuning breaks ties on N more selection seeds (``TuningConfig.tie_break_rollouts``).
``--rollouts N --selection-seed S``: the tuning's selection on N rollouts from seed S, and the
shipped law measured on the same ones, which the rule then compares with (rare falls of the walks
want hundreds of rollouts, on seeds no earlier ranking chose the shipped law on).

    python bench/mpc_horizon.py --apply OUT.json [OUT.json ...]

writes each new nominal that passes the rule into the shipped experts: its kept law fell less
than the shipped law on the selection seeds, and no more on the fresh seeds at either noise
level (where the shipped law falls nearly always, it survived longer there and no less on the fresh
seeds: ``SURVIVAL_REGIME``). Its record then has the new run's tracking numbers, the kept law's falls on the reported
seeds, its open loop measured again, ``feedback`` as the tuning writes it and ``nominal`` (the
MPC settings the run used).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from npmp_studio.clips.build import write_json_atomic
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import FeedbackConfig, FeedbackPolicy, evaluate, linearise, lqr_gains, sanitise_jacobians
from npmp_studio.experts.ilqr import ILQRConfig
from npmp_studio.experts.nominal import load_nominal, nominal_weights
from npmp_studio.experts.stage import NOISE_LEVELS, ExpertConfig, atomic_savez, mpc_for_clip
from npmp_studio.experts.tuning import TuningConfig, tune_clip
from npmp_studio.humanoid import load_humanoid
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES, REPO_ROOT


PROBE_NOMINALS = REPO_ROOT / "runs" / "mpc_horizon"
"""Where the probe's nominals go (not shipped), a folder per horizon and settings."""


def _mpc_run(clip: str, horizon: int, settings: dict) -> tuple[Path, dict, float]:
    """The probe's MPC run of a clip: its nominal's path, its record and the MPC's seconds. The
    run is the expensive part (10-20 min on the long clips), so its record is kept beside the
    nominal and a probe stopped after it (in the tuning) starts again from the saved run."""
    nominal_dir = PROBE_NOMINALS / _tag(horizon, settings)
    nominal, saved = nominal_dir / f"{clip}.npz", nominal_dir / f"{clip}.mpc.json"
    if nominal.is_file() and saved.is_file():
        run = json.loads(saved.read_text())
        if run.get("horizon") == horizon and run.get("settings") == settings:
            return nominal, run["record"], run["mpc_seconds"]
    started = time.perf_counter()
    run = mpc_for_clip(DEFAULT_REFERENCES, clip, ExpertConfig(mpc=ILQRConfig(horizon=horizon, **settings), candidates=()))
    atomic_savez(nominal, states=run["states"].astype(np.float32), controls=run["controls"].astype(np.float16))
    mpc_seconds = round(time.perf_counter() - started, 1)
    write_json_atomic(saved, {"horizon": horizon, "settings": settings, "record": run["record"], "mpc_seconds": mpc_seconds})
    return nominal, run["record"], mpc_seconds


def probe(clip: str, horizon: int, settings: dict, tuning: TuningConfig = TuningConfig()) -> dict:
    started = time.perf_counter()
    nominal, mpc_record, mpc_seconds = _mpc_run(clip, horizon, settings)
    shipped = {r["clip"]: r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())}[clip]
    result = {"clip": clip, "horizon": horizon, "settings": settings, "nominal": str(nominal), "mpc": mpc_record, "mpc_seconds": mpc_seconds,
              "shipped": {"normalized_length": shipped["normalized_length"], "mean_reward": shipped["mean_reward"],
                          "noise": shipped["noise"], "kept": shipped.get("feedback", {}).get("kept", "default"),
                          "selection_fall_rates": shipped.get("feedback", {}).get("selection_fall_rates")}}
    if mpc_record["normalized_length"] >= 1.0:  # a run that falls is no nominal for the whole clip
        _tune(result, tuning)
    result["seconds"] = round(time.perf_counter() - started, 1)
    return result


def _tune(result: dict, tuning: TuningConfig) -> None:
    """The new nominal's tuning into ``result``, and, off the default selection seeds, the shipped
    law's falls on the same seeds."""
    clip = result["clip"]
    result["tuning"] = tune_clip(clip, DEFAULT_REFERENCES, Path(result["nominal"]).parent, tuning)
    result["tuning"]["tie_break_rollouts"] = tuning.tie_break_rollouts
    result["shipped"].pop("selection_same_seeds", None)
    if (tuning.rollouts, tuning.selection_seed) != (TuningConfig.rollouts, TuningConfig.selection_seed):
        policy, states, controls, _ = _law(SHIPPED_NOMINALS, clip, nominal_weights(SHIPPED_NOMINALS, clip) or FeedbackConfig())
        run = evaluate(ClipLibrary(DEFAULT_REFERENCES).load(clip), policy, controls, states[0], tuning.selection_noise,
                       tuning.rollouts, seed=tuning.selection_seed)
        result["shipped"]["selection_same_seeds"] = {"seed": tuning.selection_seed, "rollouts": tuning.rollouts, "fall_rate": run.fall_rate,
                                                     "survival": round(run.normalized_length, 4)}


def _shipped_survival(result: dict, tuning: TuningConfig) -> None:
    """The shipped law's mean share of the clip survived on the selection seeds, for a result
    tuned before the survival rule recorded it (its falls there are kept as measured)."""
    same_seeds = result["shipped"].get("selection_same_seeds")
    if not same_seeds or "survival" in same_seeds:
        return
    clip = result["clip"]
    policy, states, controls, _ = _law(SHIPPED_NOMINALS, clip, nominal_weights(SHIPPED_NOMINALS, clip) or FeedbackConfig())
    run = evaluate(ClipLibrary(DEFAULT_REFERENCES).load(clip), policy, controls, states[0], tuning.selection_noise,
                   same_seeds["rollouts"], seed=same_seeds["seed"])
    if abs(run.fall_rate - same_seeds["fall_rate"]) > 1e-9:
        raise RuntimeError(f"{clip}: the shipped law now falls in {run.fall_rate:.3f} of the selection rollouts, "
                           f"the result says {same_seeds['fall_rate']:.3f}: the shipped expert changed since this run")
    same_seeds["survival"] = round(run.normalized_length, 4)


def _tuning_key(tuning: dict) -> tuple:
    return (tuning.get("tie_break_rollouts", 0), tuning.get("selection_rollouts", TuningConfig.rollouts),
            tuning.get("selection_seed", TuningConfig.selection_seed))


SHIPPED_NOMINALS = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
FRESH_ROLLOUTS = 40


def _law(nominal_dir: Path, clip: str, weights: FeedbackConfig):
    states, controls = load_nominal(nominal_dir, clip)
    body = load_humanoid()
    a, b, replaced = sanitise_jacobians(*linearise(body, states[:-1], controls))
    gains = lqr_gains(body, a, b, weights, states).astype(np.float32).astype(float)  # as the shipped expert stores them
    return FeedbackPolicy(states[:-1], controls, gains), states, controls, replaced


def fresh_comparison(result: dict, seed: int, rollouts: int = FRESH_ROLLOUTS) -> dict:
    """The shipped expert and the new nominal's kept law on the same fresh seeds, both noise levels."""
    clip = result["clip"]
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    laws = {"shipped": (SHIPPED_NOMINALS, nominal_weights(SHIPPED_NOMINALS, clip) or FeedbackConfig()),
            "new": (Path(result["nominal"]).parent, FeedbackConfig(**result["tuning"]["weights"]))}
    out: dict = {"seed": seed, "rollouts": rollouts, "survival": {}}
    for name, (nominal_dir, weights) in laws.items():
        policy, states, controls, _ = _law(nominal_dir, clip, weights)
        runs = {str(noise): evaluate(reference, policy, controls, states[0], noise, rollouts, seed=seed) for noise in NOISE_LEVELS}
        out[name] = {level: run.fall_rate for level, run in runs.items()}
        out["survival"][name] = {level: round(run.normalized_length, 4) for level, run in runs.items()}
    return out


MAX_TRACKING_LOSS = 0.10
"""The most a new nominal's mean reward may fall below the shipped one's (a share of it). The
falls rule lets through differences of a fall or two in hundreds of rollouts, and an MPC run
that tracks far worse can pass on those (cmu_007_05: 1.011 -> 0.730 on 1 against 3 falls of
300); the expert's tracking is a quality the records report and the NPMP learns, so a nominal
that gives up more than this of it is not taken on falls within noise."""


SURVIVAL_REGIME = TuningConfig.survival_regime
"""Where the shipped law falls in at least this share of the selection rollouts, the rule ranks
on the time survived, not on falls (as the tuning does among its candidates): there both laws
fall in (nearly) every rollout, the counts tie within a fall or two of 60, and a law that holds
the body up longer gives the datasets more of the clip. Fixed before the runs it first judged
(docs/RESULTS.md, "A survival rule for the experts that always fall")."""


def passes(result: dict) -> bool:
    """The rule: the new nominal's kept law falls less than the shipped law on the selection seeds
    and no more on the fresh seeds at either noise level, and the new nominal tracks its reference
    at least ``1 - MAX_TRACKING_LOSS`` as well (mean reward). The shipped law's selection falls
    are its record's, or, where the tuning ran on other seeds, its own on those.

    Where the shipped law falls in ``SURVIVAL_REGIME`` or more of the selection rollouts (off the
    default seeds, so that both laws were measured on the same ones), "falls less on the selection
    seeds" becomes "survives a longer share of the clip there", and on the fresh seeds the new law
    must, at each level, both fall no more and survive no less."""
    tuning, fresh = result.get("tuning"), result.get("fresh")
    same_seeds = result["shipped"].get("selection_same_seeds")
    if not tuning or not fresh or not (same_seeds or result["shipped"].get("selection_fall_rates")):
        return False
    shipped_selection = same_seeds["fall_rate"] if same_seeds else result["shipped"]["selection_fall_rates"][result["shipped"]["kept"]]
    tracks = result["mpc"]["mean_reward"] >= (1.0 - MAX_TRACKING_LOSS) * result["shipped"]["mean_reward"]
    falls_no_more = all(fresh["new"][level] <= fresh["shipped"][level] for level in fresh["new"])
    if same_seeds and SURVIVAL_REGIME is not None and shipped_selection >= SURVIVAL_REGIME:
        survival = fresh.get("survival")
        if "survival" not in same_seeds or not survival:
            return False  # measured before the survival rule: not judged on falls that tie
        return (tuning["selection_survival"][tuning["kept"]] > same_seeds["survival"] and falls_no_more
                and all(survival["new"][level] >= survival["shipped"][level] for level in survival["new"]) and tracks)
    return tuning["selection"][tuning["kept"]] < shipped_selection and falls_no_more and tracks


def apply_nominal(result: dict) -> None:
    """The new nominal (with its kept weights) and its record into the shipped experts."""
    clip, tuning = result["clip"], result["tuning"]
    new_dir = Path(result["nominal"]).parent
    weights = FeedbackConfig(**tuning["weights"])
    policy, states, controls, replaced = _law(new_dir, clip, weights)
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    open_loop = {}
    for noise in NOISE_LEVELS:
        run = evaluate(reference, policy, controls, states[0], noise, 20, feedback=False)
        open_loop[str(noise)] = {"fall_rate": run.fall_rate, "mean_reward": round(run.mean_reward, 4)}
    with np.load(new_dir / f"{clip}.npz") as nominal:
        arrays = {name: nominal[name] for name in nominal.files}
    if tuning["kept"] != "default":
        arrays["feedback_weights"] = np.array(json.dumps(tuning["weights"], sort_keys=True))
    records = json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())
    record = next(r for r in records if r["clip"] == clip)
    record.update({key: result["mpc"][key] for key in ("normalized_length", "mean_reward", "mpc_wall_s")})
    record["noise"] = tuning["reported"][tuning["kept"]]
    record["open_loop"] = open_loop
    record["jacobian_steps_replaced"] = replaced
    record["feedback"] = {"kept": tuning["kept"], "weights": tuning["weights"], "selection_fall_rates": tuning["selection"],
                          "selection_seed": tuning["selection_seed"], "selection_noise": tuning["selection_noise"],
                          "default_noise": tuning["reported"]["default"]}
    # the experts stage's MPC runs (and their selection) are what the replaced nominal came from
    replaced_run = {**result["shipped"], "mpc_settings": record.get("mpc_settings"), "stage_selection": record.pop("selection", None)}
    if record.get("nominal"):  # a nominal this probe made before: its record (and what it replaced) stays in the chain
        replaced_run["nominal"] = record["nominal"]
    record["nominal"] = {"source": "bench/mpc_horizon.py", "mpc": {"horizon": result["horizon"], **result["settings"]},
                         "replaced": replaced_run, "fresh": result["fresh"]}
    record["mpc_settings"] = dataclasses.asdict(ILQRConfig(horizon=result["horizon"], **result["settings"]))
    atomic_savez(SHIPPED_NOMINALS / f"{clip}.npz", **arrays)
    write_json_atomic(DEFAULT_EXPERTS_SUMMARY, records)


def _tag(horizon: int, settings: dict) -> str:
    return "_".join([str(horizon)] + [f"{key}={value}" for key, value in sorted(settings.items())])


def _setting(text: str) -> tuple[str, float | int]:
    key, _, value = text.partition("=")
    defaults = {field.name: field.default for field in dataclasses.fields(ILQRConfig)}
    if key not in defaults or not value:
        raise argparse.ArgumentTypeError(f"--set {text!r}: expected FIELD=VALUE with FIELD one of {sorted(defaults)}")
    # A count (horizon, iterations per step) must stay an int: ILQRConfig loops over it.
    kind = int if isinstance(defaults[key], int) else float
    try:
        return key, kind(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--set {text!r}: {key} takes {'an integer' if kind is int else 'a number'}") from None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--apply"]:
        for path in argv[1:]:
            for result in json.loads(Path(path).read_text()):
                if passes(result):
                    apply_nominal(result)
                    print(f"{result['clip']}: new nominal applied ({result['nominal']})", flush=True)
                else:
                    print(f"{result['clip']}: kept the shipped nominal", flush=True)
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("horizon", type=int)
    parser.add_argument("clips", nargs="+")
    parser.add_argument("--set", dest="settings", type=_setting, nargs="*", default=[], help="ILQRConfig FIELD=VALUE")
    parser.add_argument("--fresh-seed", type=int, default=None, help="also compare with the shipped expert on fresh seeds from this one")
    parser.add_argument("--fresh-rollouts", type=int, default=FRESH_ROLLOUTS, help="fresh rollouts per noise level")
    parser.add_argument("--rollouts", type=int, default=TuningConfig.rollouts, help="TuningConfig.rollouts: selection rollouts per candidate")
    parser.add_argument("--selection-seed", type=int, default=TuningConfig.selection_seed, help="TuningConfig.selection_seed")
    parser.add_argument("--tie-break", type=int, default=0,
                        help="TuningConfig.tie_break_rollouts (a stored tuning made with another is redone, its fresh comparison dropped)")
    args = parser.parse_args(argv)
    if args.rollouts < 1 or args.fresh_rollouts < 1:
        parser.error(f"--rollouts and --fresh-rollouts must be >= 1, got {args.rollouts} and {args.fresh_rollouts}")
    settings = dict(args.settings)
    for clip in args.clips:
        done = json.loads(args.out.read_text()) if args.out.is_file() else []
        matching = [d for d in done if d["clip"] == clip and d["horizon"] == args.horizon and d.get("settings", {}) == settings]
        tuning = TuningConfig(tie_break_rollouts=args.tie_break, rollouts=args.rollouts, selection_seed=args.selection_seed)
        if not matching:
            matching = [probe(clip, args.horizon, settings, tuning)]
            done.append(matching[0])
        elif matching[0].get("tuning") and _tuning_key(matching[0]["tuning"]) != (args.tie_break, args.rollouts, args.selection_seed):
            _tune(matching[0], tuning)
            matching[0].pop("fresh", None)
        if matching[0].get("tuning"):
            _shipped_survival(matching[0], tuning)
        fresh = matching[0].get("fresh")
        if fresh is not None and (args.fresh_seed, args.fresh_rollouts) != (fresh["seed"], fresh["rollouts"]) and args.fresh_seed is not None:
            matching[0].pop("fresh")
        if args.fresh_seed is not None and matching[0].get("tuning") and "fresh" not in matching[0]:
            matching[0]["fresh"] = fresh_comparison(matching[0], args.fresh_seed, args.fresh_rollouts)
        write_json_atomic(args.out, done)
        print(json.dumps(matching[0]), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
