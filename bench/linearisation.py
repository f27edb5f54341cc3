"""Probe (issue 3): the expert's LQR gains fitted on smoothed linearisations of the nominal, and
with a Riccati recursion that knows the action noise, against the shipped gains (forward
differences of 1e-6 at the nominal, contact-straddling steps replaced), the clip's kept weights
in every variant; falls on the selection and reported seeds.

The falls are a foot landing early or late (docs/RESULTS.md, "Why the feedback expert falls").
A 1e-6 perturbation sees a contact only once it is made, and the steps where it is made or broken
are replaced by a neighbour's; a centred difference of 1e-4..1e-2 averages the dynamics over a
neighbourhood that contains the contact's onset. The risk-sensitive recursion (LEQG, Jacobson
1973) adds the action noise's covariance ``sigma^2 B B^T`` to the cost-to-go, so the gains weigh
the directions that noise pushes hardest.

    OPENBLAS_NUM_THREADS=1 python bench/linearisation.py OUT.json CLIP [CLIP ...]    # resumable
    ... [--smoothing EPS ...] [--risk FRACTION ...]                                  # other variants

It was run on the plain laws (the assets of commit 6b88e69); the shipped laws now carry
``FeedbackConfig.risk`` themselves, which the "shipped" column then includes.

docs/RESULTS.md, "Smoothed and noise-aware linearisations".
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from npmp_studio.clips.build import write_json_atomic
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import FeedbackConfig, FeedbackPolicy, linearise, lqr_gains, sanitise_jacobians
from npmp_studio.experts.nominal import load_nominal, nominal_weights
from npmp_studio.experts.tuning import falls_on_seeds
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES
from npmp_studio.humanoid import load_humanoid

NOMINAL_DIR = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
SMOOTHING_STEPS = (1e-4, 1e-3, 1e-2)
RISK_FRACTIONS = (0.5, 0.9)
"""theta * sigma^2 as a fraction of 1 / max_t lambda_max(B^T P B) of the plain recursion: the
recursion is defined only below 1."""


def state_weights(nv: int, nx: int, config: FeedbackConfig) -> np.ndarray:
    weights = np.zeros(nx)
    weights[0:3], weights[3:6], weights[6:nv] = config.position, config.orientation, config.joints
    weights[nv:2 * nv] = config.velocity
    return weights


def risk_sensitive_gains(body, a: np.ndarray, b: np.ndarray, config: FeedbackConfig, fraction: float) -> np.ndarray:
    """LEQG gains for ``x' = A x + B (u + w)``, ``w ~ N(0, sigma^2 I)``; ``theta sigma^2`` set as
    ``fraction`` of the plain recursion's stability bound and clamped where a step would pass it."""
    q, r = np.diag(state_weights(body.nv, a.shape[1], config)), config.control * np.eye(b.shape[2])
    nu = b.shape[2]

    def recursion(scale: float):
        p, gains, peak = q.copy(), np.zeros((len(a), nu, a.shape[1])), 0.0
        for t in range(len(a) - 1, -1, -1):
            bpb = b[t].T @ p @ b[t]
            largest = float(np.linalg.eigvalsh(0.5 * (bpb + bpb.T))[-1])
            peak = max(peak, largest)
            s = min(scale, 0.95 / largest) if scale > 0 else 0.0
            # P (I - s B B^T P)^-1 by Woodbury: P + s P B (I - s B^T P B)^-1 B^T P
            p_tilde = p + s * p @ b[t] @ np.linalg.solve(np.eye(nu) - s * bpb, b[t].T @ p) if s > 0 else p
            p_tilde = 0.5 * (p_tilde + p_tilde.T)
            gains[t] = np.linalg.solve(r + b[t].T @ p_tilde @ b[t], b[t].T @ p_tilde @ a[t])
            p = q + a[t].T @ p_tilde @ (a[t] - b[t] @ gains[t])
            p = 0.5 * (p + p.T)
        return gains, peak

    _, peak = recursion(0.0)
    gains, _ = recursion(fraction / peak)
    return gains


def probe(clip: str, smoothing_steps=SMOOTHING_STEPS, risk_fractions=RISK_FRACTIONS) -> dict:
    started = time.perf_counter()
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    states, controls = load_nominal(NOMINAL_DIR, clip)
    weights = nominal_weights(NOMINAL_DIR, clip) or FeedbackConfig()
    body = load_humanoid()

    def as_policy(gains: np.ndarray) -> FeedbackPolicy:
        return FeedbackPolicy(states[:-1], controls, gains.astype(np.float32).astype(float))

    a, b, replaced = sanitise_jacobians(*linearise(body, states[:-1], controls))
    policies = {"shipped": as_policy(lqr_gains(body, a, b, weights, states))}
    replaced_by = {"shipped": replaced}
    for eps in smoothing_steps:
        a_s, b_s, replaced_s = sanitise_jacobians(*linearise(body, states[:-1], controls, eps=eps, centered=True))
        policies[f"centred_{eps:g}"] = as_policy(lqr_gains(body, a_s, b_s, weights, states))
        replaced_by[f"centred_{eps:g}"] = replaced_s
    for fraction in risk_fractions:
        policies[f"risk_{fraction:g}"] = as_policy(risk_sensitive_gains(body, a, b, weights, fraction))
    result = {"clip": clip, "weights": weights.__dict__, "steps": len(controls), "replaced_steps": replaced_by}
    for name, policy in policies.items():
        result[name] = falls_on_seeds(reference, policy, controls, states[0])
    result["seconds"] = round(time.perf_counter() - started, 1)
    return result


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("clips", nargs="+")
    parser.add_argument("--smoothing", type=float, nargs="*", default=list(SMOOTHING_STEPS))
    parser.add_argument("--risk", type=float, nargs="*", default=list(RISK_FRACTIONS))
    args = parser.parse_args(argv)
    out = args.out
    done = json.loads(out.read_text()) if out.is_file() else []
    for clip in args.clips:
        if clip in {d["clip"] for d in done}:
            continue
        done.append(probe(clip, args.smoothing, args.risk))
        write_json_atomic(out, done)
        print(json.dumps(done[-1]), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
