"""Measurement (issue 3): every working expert's shipped law against the same law with some of
its ``FeedbackConfig`` fields changed (by default made risk-sensitive, ``risk`` = 0.95), side by
side on the reported seeds (0-19, as ``assets/experts.json``) and on fresh seeds (2000-2039, or
``--fresh-seed``), at both noise levels.

Per-clip selection on 20 rollouts mostly picks the seeds' noise (docs/RESULTS.md, "Risk-sensitive
gains"), so whether a change is applied is decided once, for all experts, on the fresh seeds'
mean fall rate.

    OPENBLAS_NUM_THREADS=1 python bench/risk_gains.py OUT.json [--shard K/N] [--clips A B ...] [--risk 0.95]    # resumable
    OPENBLAS_NUM_THREADS=1 python bench/risk_gains.py OUT.json --set clearance=1000 clearance_height=0.08 --fresh-seed 4000
    OPENBLAS_NUM_THREADS=1 python bench/risk_gains.py OUT.json --clips cmu_007_05 --set stance=100 --selection-rollouts 60

``--selection-rollouts 60`` runs the selection seeds 1000-1059 (the tuning's 20 and its 40
tie-break seeds), for a clip whose law falls in one rollout of 20 or none; ``--fresh-rollouts``
likewise more fresh seeds.

It was first run on the plain laws (the assets of commit 6b88e69); the shipped laws now carry
``risk`` = 0.95 themselves, so on today's assets ``--risk`` compares another share with it. The
changed law's results are under ``"variant"`` (``"risk"`` in the files of that first run).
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
from npmp_studio.experts.nominal import load_nominal, nominal_weights
from npmp_studio.experts.stage import NOISE_LEVELS, SELECTION_SEED
from npmp_studio.experts.tuning import RISK
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES
from npmp_studio.humanoid import load_humanoid

NOMINAL_DIR = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
FRESH_SEED, FRESH_ROLLOUTS = 2000, 40


def measure(clip: str, changes: dict[str, float | bool], fresh_seed: int = FRESH_SEED, selection_rollouts: int = 20,
            fresh_rollouts: int = FRESH_ROLLOUTS) -> dict:
    started = time.perf_counter()
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    states, controls = load_nominal(NOMINAL_DIR, clip)
    weights = nominal_weights(NOMINAL_DIR, clip) or FeedbackConfig()
    body = load_humanoid()
    a, b, _ = sanitise_jacobians(*linearise(body, states[:-1], controls))
    result: dict = {"clip": clip, "weights": dataclasses.asdict(weights), "changes": changes, "fresh_seed": fresh_seed}
    if selection_rollouts != 20:
        result["selection_rollouts"] = selection_rollouts
    if fresh_rollouts != FRESH_ROLLOUTS:
        result["fresh_rollouts"] = fresh_rollouts
    for name, config in (("shipped", weights), ("variant", dataclasses.replace(weights, **changes))):
        policy = FeedbackPolicy(states[:-1], controls, lqr_gains(body, a, b, config, states).astype(np.float32).astype(float))
        result[name] = {"selection_0.1": evaluate(reference, policy, controls, states[0], 0.1, selection_rollouts, seed=SELECTION_SEED).fall_rate}
        for noise in NOISE_LEVELS:
            reported = evaluate(reference, policy, controls, states[0], noise, 20)
            fresh = evaluate(reference, policy, controls, states[0], noise, fresh_rollouts, seed=fresh_seed)
            result[name][str(noise)] = {"fall_rate": reported.fall_rate, "mean_reward": round(reported.mean_reward, 4),
                                        "fresh_fall_rate": fresh.fall_rate}
    result["seconds"] = round(time.perf_counter() - started, 1)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--shard", default="0/1", help="K/N: every N-th clip from the K-th")
    parser.add_argument("--clips", nargs="+", default=None)
    parser.add_argument("--risk", type=float, default=None, help=f"shorthand for --set risk=R (the default: risk={RISK})")
    parser.add_argument("--set", nargs="+", default=[], metavar="FIELD=VALUE", help="FeedbackConfig fields the variant changes")
    parser.add_argument("--fresh-seed", type=int, default=FRESH_SEED)
    parser.add_argument("--selection-rollouts", type=int, default=20,
                        help="rollouts at 0.1 from the selection seed (more, e.g. 60, for a clip that falls in few)")
    parser.add_argument("--fresh-rollouts", type=int, default=FRESH_ROLLOUTS, help="rollouts per noise level from the fresh seed")
    args = parser.parse_args(argv)
    if args.selection_rollouts < 1 or args.fresh_rollouts < 1:
        parser.error(f"--selection-rollouts and --fresh-rollouts must be >= 1, got {args.selection_rollouts} and {args.fresh_rollouts}")
    fields = {field.name for field in dataclasses.fields(FeedbackConfig)}
    changes: dict[str, float | bool] = {}
    for item in args.set:
        name, _, value = item.partition("=")
        if name not in fields:
            parser.error(f"--set {item}: FeedbackConfig has no field {name!r} (fields: {', '.join(sorted(fields))})")
        try:
            changes[name] = json.loads(value)  # a number, or true / false
        except ValueError:
            parser.error(f"--set {item}: {value!r} is not a number or true / false")
        if not isinstance(changes[name], (int, float)):
            parser.error(f"--set {item}: {value!r} is not a number or true / false")
    if args.risk is not None or not changes:
        changes["risk"] = RISK if args.risk is None else args.risk
    records = [r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text()) if r.get("working", True)]
    clips = args.clips or [r["clip"] for r in records]
    shard, shards = (int(part) for part in args.shard.split("/"))
    done = json.loads(args.out.read_text()) if args.out.is_file() else []
    for clip in clips[shard::shards]:
        if clip in {d["clip"] for d in done}:
            continue
        done.append(measure(clip, changes, args.fresh_seed, args.selection_rollouts, args.fresh_rollouts))
        write_json_atomic(args.out, done)
        print(json.dumps(done[-1]), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
