"""Per-clip LQR weights for the expert's feedback law, chosen by falls under noise.

An earlier stop measured (docs/RESULTS.md, "Why the feedback expert falls under noise 0.1") that
no single set of LQR weights suits every clip: on four clips the best weights differed clip by
clip. The nominal (what the MPC executed) is kept; only the gains ``K_t`` of
``mu_E(s, t) = a*_t - K_t (s - s*_t)`` change. Each candidate's gains are fitted along the same
linearisation, evaluated on the selection seeds (not the reported ones), and the clip keeps the
candidate that falls least there (the default on a tie); the reported numbers are then measured
on the reported seeds, for the default and the kept candidate side by side.

    python -m npmp_studio.experts.tuning --out runs/tuning/shard0.json [--shard 0/2] [--clips A B ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import FeedbackConfig, FeedbackPolicy, evaluate, linearise, lqr_gains, sanitise_jacobians
from npmp_studio.experts.stage import NOISE_LEVELS, SELECTION_SEED
from npmp_studio.humanoid import load_humanoid

DEFAULT_WEIGHTS = FeedbackConfig()


def scaled_states(factor: float) -> FeedbackConfig:
    """The default weights with every state weight times ``factor`` (the control weight kept):
    stiffer feedback, ``factor`` = 10 fell least on average of the variants measured before."""
    d = DEFAULT_WEIGHTS
    return FeedbackConfig(d.position * factor, d.orientation * factor, d.joints * factor, d.velocity * factor, d.control)


CANDIDATES: dict[str, FeedbackConfig] = {
    "default": DEFAULT_WEIGHTS,
    "states_x3": scaled_states(3.0),
    "states_x10": scaled_states(10.0),
    "states_x30": scaled_states(30.0),
    "velocity_x10": dataclasses.replace(DEFAULT_WEIGHTS, velocity=DEFAULT_WEIGHTS.velocity * 10),
}


@dataclasses.dataclass(frozen=True)
class TuningConfig:
    rollouts: int = 20
    selection_noise: float = 0.1
    """Candidates are ranked by falls at this noise (the level at which most experts fall)."""


def tune_clip(clip: str, library_path: Path, nominal_dir: Path, config: TuningConfig = TuningConfig(),
              candidates: dict[str, FeedbackConfig] = CANDIDATES) -> dict:
    """The kept candidate and the default and kept candidate's fall rates on the reported seeds."""
    started = time.perf_counter()
    reference = ClipLibrary(library_path).load(clip)
    with np.load(Path(nominal_dir) / f"{clip}.npz") as nominal:
        states, controls = nominal["states"].astype(float), nominal["controls"].astype(float)
    body = load_humanoid()
    a, b, _ = sanitise_jacobians(*linearise(body, states[:-1], controls))
    policies = {name: FeedbackPolicy(states[:-1], controls, lqr_gains(body, a, b, weights).astype(np.float32).astype(float))
                for name, weights in candidates.items()}
    selection = {name: evaluate(reference, policy, controls, states[0], config.selection_noise, config.rollouts,
                                seed=SELECTION_SEED).fall_rate for name, policy in policies.items()}
    best = min(selection.values())
    kept = "default" if selection["default"] == best else min((n for n in selection if selection[n] == best), key=list(candidates).index)
    reported = {}
    for name in dict.fromkeys(["default", kept]):
        reported[name] = {}
        for noise in NOISE_LEVELS:
            result = evaluate(reference, policies[name], controls, states[0], noise, config.rollouts)
            reported[name][str(noise)] = {"fall_rate": result.fall_rate, "mean_reward": round(result.mean_reward, 4)}
    return {"clip": clip, "kept": kept, "weights": dataclasses.asdict(candidates[kept]), "selection": selection,
            "selection_seed": SELECTION_SEED, "selection_noise": config.selection_noise, "reported": reported,
            "seconds": round(time.perf_counter() - started, 1)}


def main(argv: list[str] | None = None) -> int:
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="JSON of the clips done so far (resumed)")
    parser.add_argument("--shard", default="0/1", help="K/N: every N-th clip from the K-th")
    parser.add_argument("--clips", nargs="+", default=None)
    args = parser.parse_args(argv)
    records = [r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text()) if r.get("working", True)]
    clips = [r["clip"] for r in records] if args.clips is None else args.clips
    shard, shards = (int(part) for part in args.shard.split("/"))
    done = json.loads(args.out.read_text()) if args.out.is_file() else []
    finished = {r["clip"] for r in done}
    for clip in clips[shard::shards]:
        if clip in finished:
            continue
        result = tune_clip(clip, DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY.parent / "experts")
        done.append(result)
        falls = {name: result["reported"][name]["0.1"]["fall_rate"] for name in result["reported"]}
        print(f"{clip}: kept {result['kept']} (falls at 0.1 {falls}; {result['seconds']} s)", flush=True)
        _write_json(args.out, done)
    return 0


def _write_json(path: Path, payload) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(handle, "w") as stream:
        json.dump(payload, stream, indent=1)
    os.replace(temporary, path)


if __name__ == "__main__":
    raise SystemExit(main())
