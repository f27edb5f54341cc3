"""Probe (issue 3): a phase-adaptive form of the shipped law against the law itself, on the same
fresh seeds. ``mu(s, t) = a*_tau - K_tau (s - s*_tau)`` with ``tau`` the nominal step within
``window`` steps of ``t`` nearest the state (still a function of ``(s, t)``, so LFPC's
Jacobians stay ``-K_tau``): a body that lags or leads its nominal would be steered from the
nominal's matching phase rather than pulled back to the clock's. Measured on ten clips beyond
locomotion: it falls more (docs/RESULTS.md, "A phase-adaptive law"), so it is not a law option.

    OPENBLAS_NUM_THREADS=1 python bench/phase_law.py OUT.json --clips A B ... [--seed 9500 --rollouts 40]   # resumable
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from npmp_studio.clips.build import write_json_atomic
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import FeedbackPolicy, evaluate
from npmp_studio.experts.nominal import find_expert, load_nominal
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES, REPO_ROOT

NOMINAL_DIR = DEFAULT_EXPERTS_SUMMARY.parent / "experts"


@dataclass
class PhasePolicy(FeedbackPolicy):
    window: int = 2
    metric: str = "weighted"
    """"weighted": the tangent deviation, root position and orientation 1, joints 0.3, velocities
    0.01 per unit^2 (the default LQR weights); "root": the root's horizontal distance alone
    (progress along the path)."""
    time_penalty: float = 0.0
    """Added per step^2 of ``tau - t``."""
    log: list | None = None

    def action(self, model, data, t):
        nq, nv = model.nq, model.nv
        lo, hi = max(0, t - self.window), min(len(self.controls) - 1, t + self.window)
        best, best_tau, best_dev = np.inf, t, None
        dq = np.zeros(nv)
        for tau in range(lo, hi + 1):
            ref = self.states[tau]
            if self.metric == "root":
                d = float(np.sum((data.qpos[:2] - ref[:2]) ** 2))
                mujoco.mj_differentiatePos(model, dq, 1.0, ref[:nq], data.qpos)
                dev = np.concatenate([dq, data.qvel - ref[nq:nq + nv], data.act - ref[nq + nv:]])
            else:
                mujoco.mj_differentiatePos(model, dq, 1.0, ref[:nq], data.qpos)
                dv = data.qvel - ref[nq:nq + nv]
                d = float(np.sum(dq[:6] ** 2) + 0.3 * np.sum(dq[6:] ** 2) + 0.01 * np.sum(dv ** 2))
                dev = np.concatenate([dq, dv, data.act - ref[nq + nv:]])
            d += self.time_penalty * (tau - t) ** 2
            if d < best:
                best, best_tau, best_dev = d, tau, dev
        if self.log is not None:
            self.log.append(best_tau - t)
        return np.clip(self.controls[best_tau] - self.gains[best_tau] @ best_dev, -1.0, 1.0)


VARIANTS = {
    "phase_w2": dict(window=2),
    "phase_w4": dict(window=4),
    "phase_root_w4": dict(window=4, metric="root"),
}


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("--clips", nargs="+", required=True)
    parser.add_argument("--seed", type=int, default=9500)
    parser.add_argument("--rollouts", type=int, default=40)
    parser.add_argument("--noise", type=float, nargs="+", default=[0.1])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS))
    args = parser.parse_args()
    out_path = Path(args.out)
    results = json.loads(out_path.read_text()) if out_path.exists() else {}
    library = ClipLibrary(DEFAULT_REFERENCES)
    for clip in args.clips:
        if clip in results:
            continue
        expert, _ = find_expert(clip, work_dir=REPO_ROOT / "runs" / "experts", nominal_dir=NOMINAL_DIR)
        reference = library.load(clip)
        states, controls = load_nominal(NOMINAL_DIR, clip)
        base = expert.policy
        laws = {"shipped": base}
        for name in args.variants:
            laws[name] = PhasePolicy(base.states, base.controls, base.gains, **VARIANTS[name], log=[])
        row = {}
        for name, policy in laws.items():
            row[name] = {}
            for noise in args.noise:
                run = evaluate(reference, policy, controls, states[0], noise, args.rollouts, seed=args.seed)
                row[name][str(noise)] = {"fall_rate": run.fall_rate, "survival": round(run.normalized_length, 4),
                                         "mean_reward": round(run.mean_reward, 4)}
            if getattr(policy, "log", None):
                shifts = np.array(policy.log)
                row[name]["shift_share"] = round(float(np.mean(shifts != 0)), 3)
        results[clip] = row
        write_json_atomic(out_path, results)
        print(clip, json.dumps({n: {k: v for k, v in r.items()} for n, r in row.items()}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
