"""Measurement (issue 3): the shipped experts' laws on fresh seeds, beside their records' 20
reported rollouts, so the never-fall counts can be read with their noise.

    OPENBLAS_NUM_THREADS=1 python bench/fresh_seeds.py OUT.json [--clips A B ...] [--shard K/N] [--seed 5000] [--rollouts 40]   # resumable
    python bench/fresh_seeds.py --pool OUT.json [OUT.json ...]   # every seed set's counts, and each clip's falls pooled over them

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


def pooled(results: list[dict]) -> str:
    """Per seed set (seed, rollouts): the never-fall counts; then each clip's falls summed over the sets,
    the ones that fell first (a law's rate is read from hundreds of rollouts, not from one set)."""
    sets: dict[tuple[int, int], dict[str, dict]] = {}
    for r in results:
        sets.setdefault((r["seed"], r["rollouts"]), {})[r["clip"]] = r
    lines = []
    for (seed, rollouts), by_clip in sorted(sets.items()):
        counts = ", ".join(f"{level}: {sum(r[level] == 0.0 for r in by_clip.values())}/{len(by_clip)}" for level in map(str, NOISE_LEVELS))
        lines.append(f"seeds {seed}-{seed + rollouts - 1} ({rollouts} rollouts): never falling at {counts}")
    clips = sorted({r["clip"] for r in results})
    totals = {clip: {level: (sum(round(r[level] * r["rollouts"]) for r in results if r["clip"] == clip),
                             sum(r["rollouts"] for r in results if r["clip"] == clip)) for level in map(str, NOISE_LEVELS)}
              for clip in clips}
    level = str(max(NOISE_LEVELS))
    lines.append(f"falls per clip over all sets (at {', '.join(map(str, NOISE_LEVELS))}), most at {level} first:")
    for clip in sorted(clips, key=lambda c: (-totals[c][level][0], c)):
        lines.append(f"  {clip}: " + ", ".join(f"{falls}/{n}" for falls, n in totals[clip].values()))
    return "\n".join(lines)


def _shard(text: str) -> tuple[int, int]:
    try:
        shard, shards = (int(part) for part in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: expected K/N, e.g. 0/2") from None
    if not 0 <= shard < shards:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: K must be in 0..N-1")
    return shard, shards


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, nargs="?")
    parser.add_argument("--clips", nargs="+", default=None)
    parser.add_argument("--shard", type=_shard, default=(0, 1), help="K/N: every N-th clip from the K-th")
    parser.add_argument("--seed", type=int, default=5000)
    parser.add_argument("--rollouts", type=int, default=40)
    parser.add_argument("--pool", nargs="+", type=Path, default=None, metavar="OUT.json",
                        help="measure nothing: summarise these files' seed sets and each clip's falls over them")
    args = parser.parse_args(argv)
    if args.pool is not None:
        if args.out is not None:
            parser.error("--pool takes the files to summarise; give no OUT.json beside it")
        results = []
        for path in args.pool:
            try:
                results += json.loads(path.read_text())
            except (OSError, ValueError) as error:
                parser.error(f"{path}: not a fresh_seeds.py result ({error})")
        print(pooled(results))
        return 0
    if args.out is None:
        parser.error("OUT.json is required (or --pool FILE ...)")
    if args.rollouts < 1:
        parser.error(f"--rollouts must be >= 1, got {args.rollouts}")
    records = {r["clip"]: r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())}
    clips = args.clips or [c for c, r in records.items() if r["category"] in LOCOMOTION and r.get("working", True)]
    clips = clips[args.shard[0]::args.shard[1]]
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
