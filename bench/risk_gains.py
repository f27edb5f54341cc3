"""Measurement (issue 3): every working expert's shipped law against the same law made
risk-sensitive (its kept weights, ``FeedbackConfig.risk`` = 0.95), side by side on the reported
seeds (0-19, as ``assets/experts.json``) and on fresh seeds (2000-2039), at both noise levels.

Per-clip selection on 20 rollouts mostly picks the seeds' noise (docs/RESULTS.md, "Risk-sensitive
gains"), so whether the risk-sensitive recursion is applied is decided once, for all experts, on
the fresh seeds' mean fall rate.

    OPENBLAS_NUM_THREADS=1 python bench/risk_gains.py OUT.json [--shard K/N] [--clips A B ...] [--risk 0.95]    # resumable

It was run on the plain laws (the assets of commit 6b88e69); the shipped laws now carry
``risk`` = 0.95 themselves, so on today's assets ``--risk`` compares another share with it.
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
from npmp_studio.experts.stage import NOISE_LEVELS
from npmp_studio.experts.tuning import RISK
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES
from npmp_studio.humanoid import load_humanoid

NOMINAL_DIR = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
FRESH_SEED, FRESH_ROLLOUTS = 2000, 40


def measure(clip: str, risk: float = RISK) -> dict:
    started = time.perf_counter()
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    states, controls = load_nominal(NOMINAL_DIR, clip)
    weights = nominal_weights(NOMINAL_DIR, clip) or FeedbackConfig()
    body = load_humanoid()
    a, b, _ = sanitise_jacobians(*linearise(body, states[:-1], controls))
    result: dict = {"clip": clip, "weights": dataclasses.asdict(weights), "risk": risk}
    for name, config in (("shipped", weights), ("risk", dataclasses.replace(weights, risk=risk))):
        policy = FeedbackPolicy(states[:-1], controls, lqr_gains(body, a, b, config).astype(np.float32).astype(float))
        result[name] = {}
        for noise in NOISE_LEVELS:
            reported = evaluate(reference, policy, controls, states[0], noise, 20)
            fresh = evaluate(reference, policy, controls, states[0], noise, FRESH_ROLLOUTS, seed=FRESH_SEED)
            result[name][str(noise)] = {"fall_rate": reported.fall_rate, "mean_reward": round(reported.mean_reward, 4),
                                        "fresh_fall_rate": fresh.fall_rate}
    result["seconds"] = round(time.perf_counter() - started, 1)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--shard", default="0/1", help="K/N: every N-th clip from the K-th")
    parser.add_argument("--clips", nargs="+", default=None)
    parser.add_argument("--risk", type=float, default=RISK, help="the risk-sensitive column's FeedbackConfig.risk")
    args = parser.parse_args(argv)
    records = [r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text()) if r.get("working", True)]
    clips = args.clips or [r["clip"] for r in records]
    shard, shards = (int(part) for part in args.shard.split("/"))
    done = json.loads(args.out.read_text()) if args.out.is_file() else []
    for clip in clips[shard::shards]:
        if clip in {d["clip"] for d in done}:
            continue
        done.append(measure(clip, args.risk))
        write_json_atomic(args.out, done)
        print(json.dumps(done[-1]), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
