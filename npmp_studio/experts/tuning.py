"""Per-clip LQR weights for the expert's feedback law, chosen by falls under noise.

An earlier stop measured (docs/RESULTS.md, "Why the feedback expert falls under noise 0.1") that
no single set of LQR weights suits every clip: on four clips the best weights differed clip by
clip. The nominal (what the MPC executed) is kept; only the gains ``K_t`` of
``mu_E(s, t) = a*_t - K_t (s - s*_t)`` change. Each candidate's gains are fitted along the same
linearisation, evaluated on the selection seeds (not the reported ones), and the clip keeps the
candidate that falls least there (the default on a tie); the reported numbers are then measured
on the reported seeds, for the default and the kept candidate side by side. Where every candidate
falls in nearly every selection rollout (``TuningConfig.survival_regime``), the counts differ by a
rollout or two and the candidates are ranked by the share of the clip they survive instead
(docs/RESULTS.md, "Experts ranked by the time survived").

    python -m npmp_studio.experts.tuning --out runs/tuning/shard0.json [--shard 0/2] [--clips A B ...] [--tie-break 40]
    python -m npmp_studio.experts.tuning --apply runs/tuning/shard0.json runs/tuning/shard1.json

``--apply`` writes each kept candidate into the shipped expert: the weights into its nominal
(``assets/experts/<clip>.npz``, ``feedback_weights``; :func:`npmp_studio.experts.nominal.find_expert`
fits the gains with them) and, in ``assets/experts.json``, the kept law's fall rates as the
record's ``noise`` with the tuning itself beside them (``feedback``: kept, weights, selection
fall rates, the default law's fall rates on the reported seeds). A clip that keeps the default
gets the ``feedback`` entry only, unless its nominal carried weights of its own: those are
removed, and the record reports the default law's falls. Rerunning the experts stage on a clip writes a new nominal
without weights (its tuning is then to be run again).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from npmp_studio.clips.build import write_json_atomic
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import FeedbackConfig, FeedbackPolicy, evaluate, linearise, lqr_gains, sanitise_jacobians
from npmp_studio.experts.nominal import load_nominal
from npmp_studio.experts.stage import NOISE_LEVELS, SELECTION_SEED, atomic_savez
from npmp_studio.humanoid import load_humanoid

DEFAULT_WEIGHTS = FeedbackConfig()


def scaled_states(factor: float) -> FeedbackConfig:
    """The default weights with every state weight times ``factor`` (the control weight kept):
    stiffer feedback, ``factor`` = 10 fell least on average of the variants measured before."""
    d = DEFAULT_WEIGHTS
    return FeedbackConfig(d.position * factor, d.orientation * factor, d.joints * factor, d.velocity * factor, d.control)


WEIGHT_SETS: dict[str, FeedbackConfig] = {
    "default": DEFAULT_WEIGHTS,
    "states_x3": scaled_states(3.0),
    "states_x10": scaled_states(10.0),
    "states_x30": scaled_states(30.0),
    "velocity_x10": dataclasses.replace(DEFAULT_WEIGHTS, velocity=DEFAULT_WEIGHTS.velocity * 10),
}
RISK = 0.95
"""The risk-sensitive recursion's share of each step's bound (``FeedbackConfig.risk``): on the 11
locomotion experts that fell, 60 rollouts on fresh seeds, it fell less at both noise levels
(docs/RESULTS.md, "Risk-sensitive gains")."""
CLEARANCE = {"clearance": 1000.0, "clearance_height": 0.08}
"""The swing-foot clearance cost (``FeedbackConfig.clearance``): noisy rollouts of the walks fell
when a swing toe scuffed the floor; with it the locomotion experts fell far less, some jumps and
get-ups more, so each clip chooses (docs/RESULTS.md, "Swing-foot clearance")."""
CANDIDATES: dict[str, FeedbackConfig] = {
    **WEIGHT_SETS,
    **{f"{name}_risk": dataclasses.replace(weights, risk=RISK) for name, weights in WEIGHT_SETS.items()},
    **{f"{name}_risk_clear": dataclasses.replace(weights, risk=RISK, **CLEARANCE) for name, weights in WEIGHT_SETS.items()},
}
"""The five weight sets, plain, risk-sensitive, and risk-sensitive with the clearance cost; on a
tie the earlier (plain, then default) is kept."""


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    rollouts: int = 20
    """Selection rollouts per candidate (seeds from ``selection_seed``)."""
    selection_seed: int = SELECTION_SEED
    """The first selection seed (the tie-break's follow the selection's). A law kept for having
    fallen least on some seeds has a fall rate there below its own, so ranking it again against
    other laws wants seeds no earlier ranking used (docs/RESULTS.md, "Stray falls of the walks
    measured on 500 rollouts")."""
    reported_rollouts: int = 20
    """Rollouts per noise level on the reported seeds (0, 1, ...): the records' 20."""
    selection_noise: float = 0.1
    """Candidates are ranked by falls at this noise (the level at which most experts fall)."""
    tie_break_rollouts: int = 0
    """When several candidates tie at the fewest selection falls (often all at 0 of 20), rank the
    tied ones again on this many further selection seeds (those after the first ``rollouts``),
    by their falls over all; 0: the tie keeps the default, else the earliest candidate."""
    survival_regime: float | None = 0.9
    """When even the candidate that falls least falls in at least this share of the selection
    rollouts, rank the candidates by the mean share of the clip their selection rollouts survive
    (the longest kept; a tie keeps the default, else the earliest), not by their falls: there all
    of them fall and a law that holds the body up longer gives the datasets more of the clip.
    None: always by falls (the rule before)."""


def falls_on_seeds(reference, policy: FeedbackPolicy, controls: np.ndarray, start: np.ndarray, rollouts: int = 20) -> dict:
    """A law's falls as the probes of the feedback law report them: at noise 0.1 on the selection
    seeds (``selection_0.1``) and, per noise level, on the reported seeds (fall rate, mean reward)."""
    result: dict = {"selection_0.1": evaluate(reference, policy, controls, start, 0.1, rollouts, seed=SELECTION_SEED).fall_rate}
    for noise in NOISE_LEVELS:
        run = evaluate(reference, policy, controls, start, noise, rollouts)
        result[str(noise)] = {"fall_rate": run.fall_rate, "mean_reward": round(run.mean_reward, 4)}
    return result


def tune_clip(clip: str, library_path: Path, nominal_dir: Path, config: TuningConfig = TuningConfig(),
              candidates: dict[str, FeedbackConfig] = CANDIDATES) -> dict:
    """The kept candidate and the default and kept candidate's fall rates on the reported seeds."""
    started = time.perf_counter()
    reference = ClipLibrary(library_path).load(clip)
    states, controls = load_nominal(nominal_dir, clip)
    body = load_humanoid()
    a, b, _ = sanitise_jacobians(*linearise(body, states[:-1], controls))
    policies = {name: FeedbackPolicy(states[:-1], controls, lqr_gains(body, a, b, weights, states).astype(np.float32).astype(float))
                for name, weights in candidates.items()}
    runs = {name: evaluate(reference, policy, controls, states[0], config.selection_noise, config.rollouts, seed=config.selection_seed)
            for name, policy in policies.items()}
    selection = {name: run.fall_rate for name, run in runs.items()}
    survival = {name: round(run.normalized_length, 4) for name, run in runs.items()}
    ranked_by = "survival" if config.survival_regime is not None and min(selection.values()) >= config.survival_regime else "falls"
    if ranked_by == "survival":
        longest = max(survival.values())
        tied = [name for name in candidates if survival[name] == longest]
    else:
        best = min(selection.values())
        tied = [name for name in candidates if selection[name] == best]
    tie_break = {}
    if ranked_by == "falls" and config.tie_break_rollouts > 0 and len(tied) > 1:
        tie_break = {name: evaluate(reference, policies[name], controls, states[0], config.selection_noise, config.tie_break_rollouts,
                                    seed=config.selection_seed + config.rollouts).fall_rate for name in tied}
        fewest = min(tie_break.values())
        tied = [name for name in tied if tie_break[name] == fewest]
    kept = "default" if "default" in tied else tied[0]
    reported = {}
    for name in dict.fromkeys(["default", kept]):
        reported[name] = {}
        for noise in NOISE_LEVELS:
            result = evaluate(reference, policies[name], controls, states[0], noise, config.reported_rollouts)
            reported[name][str(noise)] = {"fall_rate": result.fall_rate, "mean_reward": round(result.mean_reward, 4)}
    return {"clip": clip, "kept": kept, "weights": dataclasses.asdict(candidates[kept]), "selection": selection,
            "selection_survival": survival, "ranked_by": ranked_by, "selection_rollouts": config.rollouts,
            "selection_seed": config.selection_seed, "selection_noise": config.selection_noise, "reported": reported,
            **({"tie_break": tie_break, "tie_break_seed": config.selection_seed + config.rollouts} if tie_break else {}),
            "seconds": round(time.perf_counter() - started, 1)}


def apply_tuning(results: list[dict], nominal_dir: Path, summary_path: Path) -> int:
    """Write the kept weights into the nominals and the records (see the module's docstring);
    returns how many nominals now carry weights of their own."""
    records = json.loads(Path(summary_path).read_text())
    by_clip = {record["clip"]: record for record in records}
    changed = 0
    for result in results:
        clip, kept = result["clip"], result["kept"]
        if clip not in by_clip:
            raise ValueError(f"{summary_path}: no record for tuned clip {clip!r}")
        path = Path(nominal_dir) / f"{clip}.npz"
        with np.load(path) as nominal:
            carried = "feedback_weights" in nominal.files
            arrays = {name: nominal[name] for name in nominal.files if name != "feedback_weights"}
        if kept != "default":
            arrays["feedback_weights"] = np.array(json.dumps(result["weights"], sort_keys=True))
            changed += 1
        if kept != "default" or carried:  # a default kept leaves an untuned nominal (and its hash) as it is
            atomic_savez(path, **arrays)
        record = by_clip[clip]
        if kept != "default" or carried:  # a law given up for the default reports the default's falls
            record["noise"] = result["reported"][kept]
        record["feedback"] = {"kept": kept, "weights": result["weights"], "selection_fall_rates": result["selection"],
                              "selection_seed": result["selection_seed"], "selection_noise": result["selection_noise"],
                              "default_noise": result["reported"]["default"],
                              **{key: result[key] for key in ("tie_break", "tie_break_seed", "variant_selection", "variant_fresh", "selection_survival",
                                                                "ranked_by", "selection_rollouts", "fresh_check") if key in result}}
    write_json_atomic(summary_path, records)
    return changed


def main(argv: list[str] | None = None) -> int:
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="JSON of the clips done so far (resumed)")
    parser.add_argument("--apply", type=Path, nargs="+", default=None, help="--out files whose kept weights go into the shipped experts")
    parser.add_argument("--shard", default="0/1", help="K/N: every N-th clip from the K-th")
    parser.add_argument("--clips", nargs="+", default=None)
    parser.add_argument("--tie-break", type=int, default=0, help="TuningConfig.tie_break_rollouts (0: a tie keeps the default)")
    parser.add_argument("--rollouts", type=int, default=TuningConfig.rollouts, help="selection rollouts per candidate")
    parser.add_argument("--selection-seed", type=int, default=TuningConfig.selection_seed, help="TuningConfig.selection_seed")
    parser.add_argument("--by-falls-only", action="store_true",
                        help="rank by falls even where every candidate falls nearly always (TuningConfig.survival_regime None)")
    args = parser.parse_args(argv)
    if args.tie_break < 0:
        parser.error(f"--tie-break must be >= 0, got {args.tie_break}")
    if args.rollouts < 1:
        parser.error(f"--rollouts must be >= 1, got {args.rollouts}")
    nominal_dir = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
    if args.apply:
        results = [result for path in args.apply for result in json.loads(path.read_text())]
        changed = apply_tuning(results, nominal_dir, DEFAULT_EXPERTS_SUMMARY)
        print(f"{len(results)} clips tuned, {changed} keep weights of their own: {nominal_dir}, {DEFAULT_EXPERTS_SUMMARY}")
        return 0
    if args.out is None:
        parser.error("--out is required (or --apply)")
    by_clip = {r["clip"]: r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())}
    unknown = sorted(set(args.clips or ()) - set(by_clip))
    if unknown:
        parser.error(f"{DEFAULT_EXPERTS_SUMMARY} has no expert for {unknown}")
    # A clip whose MPC fell has no law to tune: its few steps' fall rates would mean nothing.
    not_working = [clip for clip in (args.clips or ()) if not by_clip[clip].get("working", True)]
    if not_working:
        print(f"skipped (their experts do not track the whole clip): {not_working}", flush=True)
    clips = [clip for clip in (args.clips or list(by_clip)) if by_clip[clip].get("working", True)]
    shard, shards = (int(part) for part in args.shard.split("/"))
    done = json.loads(args.out.read_text()) if args.out.is_file() else []
    finished = {r["clip"] for r in done}
    for clip in clips[shard::shards]:
        if clip in finished:
            continue
        result = tune_clip(clip, DEFAULT_REFERENCES, nominal_dir, TuningConfig(
            rollouts=args.rollouts, tie_break_rollouts=args.tie_break, selection_seed=args.selection_seed,
            survival_regime=None if args.by_falls_only else TuningConfig.survival_regime))
        done.append(result)
        falls = {name: result["reported"][name]["0.1"]["fall_rate"] for name in result["reported"]}
        print(f"{clip}: kept {result['kept']} (falls at 0.1 {falls}; {result['seconds']} s)", flush=True)
        write_json_atomic(args.out, done)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
