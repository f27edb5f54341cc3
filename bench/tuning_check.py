"""Measurement (issue 3): the feedback-law tuning on 60 selection rollouts, with the shipped law
among the candidates, checked on fresh seeds before anything is shipped.

For each clip the tuning (:func:`npmp_studio.experts.tuning.tune_clip`) runs over its 15
candidates (or, with ``--variants``, the shipped law's one-field changes and the default weights)
and the shipped law (whatever weights the shipped nominal carries, under the name its
record gives it), on ``--rollouts`` selection seeds (1000-...). Where it keeps another law than
the shipped one, both run on fresh seeds (``--fresh-seed``, ``--fresh-rollouts`` per noise
level), and the clip passes by the rule of the regime the tuning ranked it in (fixed before the
runs):

- ranked by the time survived (every candidate falls in at least ``TuningConfig.survival_regime``
  of the selection rollouts): the kept law survives longer at noise 0.1 on the fresh seeds, and at
  0.05 falls no more and survives no less;
- ranked by falls: on the fresh seeds it falls no more at either level and less over both.

Clips whose shipped law is kept are recorded and left as they are; so is a clip whose shipped
law ties with the law the tuning keeps (``tied_with_shipped`` names that law).

    OPENBLAS_NUM_THREADS=1 python bench/tuning_check.py OUT.json [--shard K/N] [--clips A B ...]   # resumable
    OPENBLAS_NUM_THREADS=1 python bench/tuning_check.py OUT.json --variants stance=300 risk=0.98 --fresh-seed 9300 ...
    python bench/tuning_check.py OUT.json --passing PASSING.json    # the passing clips, for tuning --apply
    python -m npmp_studio.experts.tuning --apply PASSING.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from npmp_studio.clips.build import write_json_atomic
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import FeedbackConfig, FeedbackPolicy, evaluate, linearise, lqr_gains, sanitise_jacobians
from npmp_studio.experts.nominal import load_nominal, nominal_weights
from npmp_studio.experts.stage import NOISE_LEVELS
from npmp_studio.experts.quality import LOCOMOTION
from npmp_studio.experts.tuning import CANDIDATES, TuningConfig, tune_clip
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES
from npmp_studio.humanoid import load_humanoid

NOMINAL_DIR = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
FRESH_SEED, FRESH_ROLLOUTS, SELECTION_ROLLOUTS = 9100, 40, 60
MIN_FALL_RATE = 0.8
"""Clips measured by default: the working experts beyond locomotion whose record falls at least
this often at 0.1 (``--min-fall-rate``; the locomotion laws were ranked on hundreds of rollouts,
docs/RESULTS.md, "Laws ranked on hundreds of rollouts")."""


def shipped_candidates(record: dict) -> tuple[str, dict[str, FeedbackConfig]]:
    """The tuning's candidates with the shipped law among them, and the shipped law's name."""
    shipped = nominal_weights(NOMINAL_DIR, record["clip"]) or FeedbackConfig()
    same = [name for name, weights in CANDIDATES.items() if weights == shipped]
    if same:
        return same[0], dict(CANDIDATES)
    name = record.get("feedback", {}).get("kept") or "shipped"
    if name in CANDIDATES:  # a record whose name no longer matches its nominal's weights
        name = f"{name}_shipped"
    return name, {**CANDIDATES, name: shipped}


def variant_candidates(record: dict, variants: dict[str, float]) -> tuple[str, dict[str, FeedbackConfig]]:
    """The shipped law first, then each one-field change of it (``--variants``), and the default
    weights (the records report the default law beside the kept one); not the other 14."""
    shipped_name, candidates = shipped_candidates(record)
    shipped = candidates[shipped_name]
    laws = {shipped_name: shipped, "default": CANDIDATES["default"]}
    for field, value in variants.items():
        changed = dataclasses.replace(shipped, **{field: value})
        if changed != shipped:
            laws[f"{shipped_name}_{field}{value:g}"] = changed
    return shipped_name, laws


def fresh_check(clip: str, laws: dict[str, FeedbackConfig], seed: int, rollouts: int) -> dict:
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    states, controls = load_nominal(NOMINAL_DIR, clip)
    body = load_humanoid()
    a, b, _ = sanitise_jacobians(*linearise(body, states[:-1], controls))
    out: dict = {"seed": seed, "rollouts": rollouts}
    for name, weights in laws.items():
        policy = FeedbackPolicy(states[:-1], controls, lqr_gains(body, a, b, weights, states).astype("float32").astype(float))
        out[name] = {}
        for noise in NOISE_LEVELS:
            run = evaluate(reference, policy, controls, states[0], noise, rollouts, seed=seed)
            out[name][str(noise)] = {"fall_rate": run.fall_rate, "survival": round(run.normalized_length, 4),
                                     "mean_reward": round(run.mean_reward, 4)}
    return out


def passes(check: dict, shipped: str, kept: str, ranked_by: str) -> bool:
    """The rule of the regime (see the module's docstring)."""
    old, new = check[shipped], check[kept]
    if ranked_by == "survival":
        return (new["0.1"]["survival"] > old["0.1"]["survival"] and new["0.05"]["fall_rate"] <= old["0.05"]["fall_rate"]
                and new["0.05"]["survival"] >= old["0.05"]["survival"])
    falls = [(new[level]["fall_rate"], old[level]["fall_rate"]) for level in ("0.05", "0.1")]
    return all(n <= o for n, o in falls) and sum(n for n, _ in falls) < sum(o for _, o in falls)


def keep_shipped_on_a_tie(result: dict, shipped: str, candidates: dict[str, FeedbackConfig]) -> None:
    """Name the shipped law in a ``tune_clip`` result (``shipped``), and keep it where it ties with
    the law the tuning kept: a tie is no evidence for a change, and the tuning's own tie rule (the
    default, else the earliest candidate) would swap laws on a draw."""
    result["shipped"] = shipped
    score = result["selection_survival"] if result["ranked_by"] == "survival" else result["selection"]
    if result["kept"] != shipped and score[result["kept"]] == score[shipped]:
        result.update(tied_with_shipped=result["kept"], kept=shipped, weights=dataclasses.asdict(candidates[shipped]))


def measure(record: dict, rollouts: int, fresh_seed: int, fresh_rollouts: int, variants: dict[str, float] | None = None,
            selection_seed: int = TuningConfig.selection_seed) -> dict:
    clip = record["clip"]
    shipped, candidates = variant_candidates(record, variants) if variants else shipped_candidates(record)
    result = tune_clip(clip, DEFAULT_REFERENCES, NOMINAL_DIR, TuningConfig(rollouts=rollouts, selection_seed=selection_seed), candidates)
    keep_shipped_on_a_tie(result, shipped, candidates)
    if result["kept"] != shipped:
        check = fresh_check(clip, {shipped: candidates[shipped], result["kept"]: candidates[result["kept"]]}, fresh_seed, fresh_rollouts)
        result["fresh_check"] = check
        result["passes"] = passes(check, shipped, result["kept"], result["ranked_by"])
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--shard", default="0/1", help="K/N: every N-th clip from the K-th")
    parser.add_argument("--clips", nargs="+", default=None)
    parser.add_argument("--rollouts", type=int, default=SELECTION_ROLLOUTS, help="selection rollouts per candidate at 0.1")
    parser.add_argument("--selection-seed", type=int, default=TuningConfig.selection_seed,
                        help="the first selection seed: one no earlier ranking used, where the shipped law was chosen on the default's")
    parser.add_argument("--fresh-seed", type=int, default=FRESH_SEED)
    parser.add_argument("--fresh-rollouts", type=int, default=FRESH_ROLLOUTS)
    parser.add_argument("--min-fall-rate", type=float, default=MIN_FALL_RATE, help="without --clips: the records' fall rate at 0.1 from which a clip is measured")
    parser.add_argument("--variants", nargs="+", default=[], metavar="FIELD=VALUE",
                        help="candidates: the shipped law and these one-field changes of it (instead of the tuning's 15)")
    parser.add_argument("--passing", type=Path, default=None, help="write OUT's passing clips here (tuning --apply format) and stop")
    args = parser.parse_args(argv)
    if args.passing is not None:
        results = [r for path in [args.out] for r in json.loads(path.read_text()) if r.get("passes")]
        write_json_atomic(args.passing, results)
        print(f"{len(results)} passing: {[r['clip'] for r in results]}")
        return 0
    if args.rollouts < 1 or args.fresh_rollouts < 1:
        parser.error(f"--rollouts and --fresh-rollouts must be >= 1, got {args.rollouts} and {args.fresh_rollouts}")
    fields = {field.name: field for field in dataclasses.fields(FeedbackConfig)}
    variants: dict[str, float] = {}
    for item in args.variants:
        name, _, value = item.partition("=")
        if name not in fields or fields[name].type not in ("float", float):
            parser.error(f"--variants {item}: FeedbackConfig has no number field {name!r}")
        try:
            variants[name] = float(value)
        except ValueError:
            parser.error(f"--variants {item}: {value!r} is not a number")
    records = {r["clip"]: r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text()) if r.get("working", True)}
    unknown = sorted(set(args.clips or ()) - set(records))
    if unknown:
        parser.error(f"{DEFAULT_EXPERTS_SUMMARY} has no working expert for {unknown}")
    clips = args.clips or [c for c, r in records.items()
                           if r["category"] not in LOCOMOTION and r["noise"]["0.1"]["fall_rate"] >= args.min_fall_rate]
    shard, shards = (int(part) for part in args.shard.split("/"))
    done = json.loads(args.out.read_text()) if args.out.is_file() else []
    for clip in clips[shard::shards]:
        if clip in {d["clip"] for d in done}:
            continue
        done.append(measure(records[clip], args.rollouts, args.fresh_seed, args.fresh_rollouts, variants, args.selection_seed))
        write_json_atomic(args.out, done)
        r = done[-1]
        print(f"{clip}: {r['ranked_by']}, shipped {r['shipped']}, kept {r['kept']}"
              f"{'' if 'passes' not in r else ', passes' if r['passes'] else ', fails the fresh check'} ({r['seconds']} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
