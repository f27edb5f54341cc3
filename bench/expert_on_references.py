"""Does the references stage make clips trackable? The iLQR MPC expert on one clip, on the raw
retargeted reference and on the physically consistent one, side by side.

    OPENBLAS_NUM_THREADS=1 python bench/expert_on_references.py CLIP [raw|refs] [--steps N]
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.mpc import raw_feedforward, run_expert
from npmp_studio.facade import DEFAULT_LIBRARY, DEFAULT_REFERENCES


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("clip")
    parser.add_argument("source", choices=["raw", "refs"])
    parser.add_argument("--steps", type=int, default=None)
    args = parser.parse_args()
    if args.source == "refs":
        library = ClipLibrary(DEFAULT_REFERENCES)
        reference = library.load(args.clip)
        extras = library.extras(args.clip)
        ctrl, act0 = extras["ctrl"].astype(float), extras["act0"].astype(float)
    else:
        reference = ClipLibrary(DEFAULT_LIBRARY).load(args.clip)
        ctrl, act0 = raw_feedforward(reference)
    run = run_expert(reference, ctrl, act0, max_steps=args.steps,
                     progress=lambda t, r: print(t, round(r.reward, 3), round(r.termination_error, 3), flush=True) if t % 10 == 0 else None)
    summary = {
        "clip": args.clip, "source": args.source, "normalized_length": round(run.normalized_length, 3),
        "survived_steps": run.survived_steps, "clip_steps": run.clip_steps,
        "mean_reward": round(float(np.mean(run.rewards)), 4), "wall_s": round(run.wall_s, 1),
        "wall_s_per_clip_s": round(run.wall_s / max(run.survived_steps, 1) / reference.dt_s, 1),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
