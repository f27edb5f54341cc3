"""Probe (issue 3): the expert's LQR gains fitted on Jacobians averaged over the states its noisy
rollouts visit (a statistical linearisation) against the shipped ones (finite differences at the
nominal alone), the clip's kept weights in both; falls on the selection and reported seeds.

    OPENBLAS_NUM_THREADS=1 python bench/statlin.py OUT.json CLIP [CLIP ...]    # resumable

docs/RESULTS.md, "Jacobians averaged over the states noisy rollouts visit".
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

from npmp_studio.clips.build import write_json_atomic
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import FeedbackConfig, FeedbackPolicy, linearise, lqr_gains, sanitise_jacobians
from npmp_studio.experts.nominal import load_nominal, nominal_weights
from npmp_studio.experts.tuning import falls_on_seeds
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES
from npmp_studio.humanoid import load_humanoid
from npmp_studio.sim import ReferenceFeatures, TrackingEnv

NOMINAL_DIR = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
SAMPLE_ROLLOUTS = 8
SAMPLE_NOISE = 0.1
SAMPLE_SEED = 5000
"""Apart from the reported (0-19) and selection (1000-1019) seeds."""


def visited_points(reference, policy: FeedbackPolicy, start: np.ndarray) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    """Per control step, (state, the law's action there) of the sample rollouts still up."""
    env = TrackingEnv(ReferenceFeatures.from_trajectory(reference))
    nq, nv = env.model.nq, env.model.nv
    steps = min(len(policy.controls), env.last_step)
    points: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in range(steps)]
    for k in range(SAMPLE_ROLLOUTS):
        rng = np.random.default_rng(SAMPLE_SEED + k)
        env.reset(0)
        env.data.qpos[:], env.data.qvel[:], env.data.act[:] = start[:nq], start[nq:nq + nv], start[nq + nv:]
        mujoco.mj_forward(env.model, env.data)
        for t in range(steps):
            action = policy.action(env.model, env.data, t)
            points[t].append((np.concatenate([env.data.qpos, env.data.qvel, env.data.act]), action))
            if env.step(np.clip(action + SAMPLE_NOISE * rng.standard_normal(len(action)), -1, 1)).failed:
                break
    return points


def probe(clip: str) -> dict:
    started = time.perf_counter()
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    states, controls = load_nominal(NOMINAL_DIR, clip)
    weights = nominal_weights(NOMINAL_DIR, clip) or FeedbackConfig()
    body = load_humanoid()
    a_raw, b_raw = linearise(body, states[:-1], controls)
    a_nominal, b_nominal, _ = sanitise_jacobians(a_raw, b_raw)
    shipped = FeedbackPolicy(states[:-1], controls, lqr_gains(body, a_nominal, b_nominal, weights, states).astype(np.float32).astype(float))
    limit = 5.0 * np.median(np.abs(a_raw).max(axis=(1, 2)))  # sanitise_jacobians' threshold
    a_mean, b_mean, used = a_nominal.copy(), b_nominal.copy(), []
    for t, points in enumerate(visited_points(reference, shipped, states[0])):
        if not points:
            used.append(1)
            continue
        a_s, b_s = linearise(body, np.array([p[0] for p in points]), np.array([p[1] for p in points]))
        regular = np.abs(a_s).max(axis=(1, 2)) <= limit
        a_mean[t] = np.concatenate([a_nominal[t:t + 1], a_s[regular]]).mean(axis=0)
        b_mean[t] = np.concatenate([b_nominal[t:t + 1], b_s[regular]]).mean(axis=0)
        used.append(1 + int(regular.sum()))
    averaged = FeedbackPolicy(states[:-1], controls, lqr_gains(body, a_mean, b_mean, weights, states).astype(np.float32).astype(float))
    result = {"clip": clip, "weights": weights.__dict__, "samples_per_step_mean": float(np.mean(used))}
    for name, policy in (("nominal_fd", shipped), ("averaged", averaged)):
        result[name] = falls_on_seeds(reference, policy, controls, states[0])
    result["seconds"] = round(time.perf_counter() - started, 1)
    return result


def main(argv: list[str]) -> int:
    if len(argv) < 2:
        print(__doc__, file=sys.stderr)
        return 2
    out = Path(argv[0])
    done = json.loads(out.read_text()) if out.is_file() else []
    for clip in argv[1:]:
        if clip in {d["clip"] for d in done}:
            continue
        done.append(probe(clip))
        write_json_atomic(out, done)
        print(json.dumps(done[-1]), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
