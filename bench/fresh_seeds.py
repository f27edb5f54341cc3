"""Measurement (issue 3): the shipped experts' laws on fresh seeds, beside their records' 20
reported rollouts, so the never-fall counts can be read with their noise.

    OPENBLAS_NUM_THREADS=1 python bench/fresh_seeds.py OUT.json [--clips A B ...] [--seed 5000] [--rollouts 40]   # resumable

Default clips: the locomotion experts (``experts.quality.LOCOMOTION``). Each law is the one
``find_expert`` fits along the shipped nominal with its stored weights (as the app and the
datasets use it); the seeds default to 5000 on, which no selection, tie-break or earlier fresh
comparison used (1000-1599, 2000-2039, 4000-4099).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from npmp_studio.clips.build import write_json_atomic
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import evaluate
from npmp_studio.experts.nominal import find_expert, load_nominal
from npmp_studio.experts.quality import LOCOMOTION
from npmp_studio.experts.stage import NOISE_LEVELS
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES, REPO_ROOT

NOMINAL_DIR = DEFAULT_EXPERTS_SUMMARY.parent / "experts"


def measure(clip: str, seed: int, rollouts: int) -> dict:
    expert, _ = find_expert(clip, work_dir=REPO_ROOT / "runs" / "experts", nominal_dir=NOMINAL_DIR)
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    states, controls = load_nominal(NOMINAL_DIR, clip)
    return {"clip": clip, "seed": seed, "rollouts": rollouts,
            **{str(noise): evaluate(reference, expert.policy, controls, states[0], noise, rollouts, seed=seed).fall_rate
               for noise in NOISE_LEVELS}}


def summary(results: list[dict], records: dict[str, dict]) -> str:
    lines = []
    for level in map(str, NOISE_LEVELS):
        fresh = sum(r[level] == 0.0 for r in results)
        reported = sum(records[r["clip"]]["noise"][level]["fall_rate"] == 0.0 for r in results)
        mean = sum(r[level] for r in results) / max(len(results), 1)
        lines.append(f"noise {level}: never falling {reported}/{len(results)} on the reported seeds, {fresh}/{len(results)} "
                     f"on the fresh ones (mean fresh fall rate {mean:.3f}); falling on fresh seeds: "
                     + (", ".join(f"{r['clip']} {r[level]:.3f}" for r in results if r[level] > 0.0) or "none"))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--clips", nargs="+", default=None)
    parser.add_argument("--seed", type=int, default=5000)
    parser.add_argument("--rollouts", type=int, default=40)
    args = parser.parse_args(argv)
    if args.rollouts < 1:
        parser.error(f"--rollouts must be >= 1, got {args.rollouts}")
    records = {r["clip"]: r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())}
    clips = args.clips or [c for c, r in records.items() if r["category"] in LOCOMOTION and r.get("working", True)]
    unknown = sorted(set(clips) - set(records))
    if unknown:
        parser.error(f"{DEFAULT_EXPERTS_SUMMARY} has no expert for {unknown}")
    done = json.loads(args.out.read_text()) if args.out.is_file() else []
    for clip in clips:
        if any(d["clip"] == clip and d["seed"] == args.seed and d["rollouts"] == args.rollouts for d in done):
            continue
        done.append(measure(clip, args.seed, args.rollouts))
        write_json_atomic(args.out, done)
        print(json.dumps(done[-1]), flush=True)
    print(summary([d for d in done if d["clip"] in clips and d["seed"] == args.seed and d["rollouts"] == args.rollouts], records))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
