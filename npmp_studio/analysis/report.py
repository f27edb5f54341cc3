"""The latent tools' numbers for docs/RESULTS.md: latent optimisation on the failed one-shot
imitations, and splices between clip categories with and without a transition window.

    python -m npmp_studio.analysis.report EVAL_JSON [--model models/npmp.pt] [--pairs 8] [--relabel-rounds N]
        [--shard K/N] [--out OUT.json]
    python -m npmp_studio.analysis.report --summarise OUT1.json OUT2.json ...

EVAL_JSON: ``npmp-studio eval --json`` of the same model (picks the failed clips). ``--shard K/N``
optimises every N-th failed clip from the K-th (N processes share the cores); ``--summarise``
reads the shards' ``--out`` files and prints the optimisation table and medians over all (a clip
in several files counts once, with the last file's record: a rerun of some clips with more
rounds, ``--clips``, replaces their first records).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import statistics
from pathlib import Path

import numpy as np

from npmp_studio.atomic import write_json


def main(argv: list[str] | None = None) -> int:
    import torch

    from npmp_studio.analysis.session import LatentSession
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_MODEL, DEFAULT_REFERENCES

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("evaluation", type=Path, nargs="?")
    parser.add_argument("--summarise", type=Path, nargs="+", default=None,
                        help="shards' --out files to summarise (a clip in several: the last file's record)")
    parser.add_argument("--shard", default="0/1", help="K/N: every N-th failed clip from the K-th")
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    parser.add_argument("--pairs", type=int, default=8, help="splices per category pair")
    parser.add_argument("--segment", type=int, default=25, help="control steps per segment")
    parser.add_argument("--window", type=int, default=6)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--relabel-rounds", type=int, default=None, help="latent optimisation's relabelling rounds (default: OptimiseConfig's)")
    parser.add_argument("--search-rounds", type=int, default=None, help="rounds of the search in physics (default: OptimiseConfig's)")
    parser.add_argument("--wide-search-rounds", type=int, default=None,
                        help="rounds of the second search, from further back before the fall, while the run still falls (default: OptimiseConfig's)")
    parser.add_argument("--latents-dir", type=Path, default=None,
                        help="save each clip's optimised and one-shot latents here as CLIP.npz (the app's replay format)")
    parser.add_argument("--relabel-tuned-law", action="store_true",
                        help="label with the experts' per-clip tuned LQR weights (default: the default weights)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--clips", nargs="+", default=None,
                        help="only these of the failed clips, in this order (e.g. a rerun with more rounds of those not yet at 0.80)")
    args = parser.parse_args(argv)
    if args.summarise:
        by_clip = {record["clip"]: record for path in args.summarise for record in json.loads(path.read_text())["optimised"]}
        print(optimisation_table([by_clip[clip] for clip in sorted(by_clip)]))
        return 0
    if args.evaluation is None:
        parser.error("EVAL_JSON is required (or --summarise)")
    shard, shards = (int(part) for part in args.shard.split("/"))
    from npmp_studio.analysis.optimise import OptimiseConfig

    config = OptimiseConfig(relabel_tuned_law=args.relabel_tuned_law)
    if args.relabel_rounds is not None:
        config = dataclasses.replace(config, relabel_rounds=args.relabel_rounds)
    if args.search_rounds is not None:
        config = dataclasses.replace(config, search_rounds=args.search_rounds)
    if args.wide_search_rounds is not None:
        config = dataclasses.replace(config, wide_search_rounds=args.wide_search_rounds)
    records = json.loads(args.evaluation.read_text())["clips"]
    failed = [r["clip"] for r in records if r["relative_return"] is not None and r["relative_return"] < 0.5]
    if args.clips is not None:
        unknown = sorted(set(args.clips) - set(failed))
        if unknown:
            parser.error(f"--clips: not failed clips of {args.evaluation}: {', '.join(unknown)}")
        failed = list(dict.fromkeys(args.clips))  # in the order given: the likeliest first if a run is cut short
    failed = failed[shard::shards]
    torch.set_num_threads(args.threads)
    session = LatentSession(args.model, DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY, DEFAULT_EXPERTS_SUMMARY.parent / "experts")
    optimised = []
    for clip in failed:
        result = session.optimise(clip, config)
        optimised.append({k: v for k, v in result.items() if k not in ("latents", "initial_latents")})
        if args.latents_dir is not None:
            from npmp_studio.experts.stage import atomic_savez

            args.latents_dir.mkdir(parents=True, exist_ok=True)
            atomic_savez(args.latents_dir / f"{clip}.npz", clip=clip, latents=result["latents"], initial_latents=result["initial_latents"])
        print(f"optimise {clip}: {result['before']['relative_return']} -> {result['after']['relative_return']} ({result['seconds']} s)", flush=True)
        if args.out is not None:  # after each clip: a long run's finished clips survive a kill
            write_json(args.out, {"optimised": optimised, "splices": []})
    trained = set(session.meta["clips"])
    by_category: dict[str, list[str]] = {}
    for info in session.library.infos():
        if info.name in trained:
            by_category.setdefault(info.category, []).append(info.name)
    rng = np.random.default_rng(0)
    splices = []
    for first, second in itertools.product(sorted(by_category), repeat=2):
        for _ in range(args.pairs):
            a, b = rng.choice(by_category[first]), rng.choice(by_category[second])
            la, lb = len(session.latents(a)), len(session.latents(b))
            if la < args.segment + 1 or lb < args.segment + 1:
                continue
            sa, sb = int(rng.integers(0, la - args.segment)), int(rng.integers(0, lb - args.segment))
            specs = [f"{a}:{sa}-{sa + args.segment}", f"{b}:{sb}-{sb + args.segment}"]
            for window in (0, args.window):
                result = session.splice(specs, window)
                splices.append({"pair": f"{first}->{second}", "specs": specs, "window": window, "stayed_up": result.stayed_up,
                                "survived_steps": result.survived_steps, "total_steps": result.total_steps})
    table = {}
    for s in splices:
        table.setdefault(s["pair"], {}).setdefault(s["window"], []).append(s["stayed_up"])
    print("\n| pair | splices | stayed up, no window | stayed up, window %d |" % args.window)
    print("|---|---|---|---|")
    for pair, windows in table.items():
        print(f"| {pair} | {len(windows[0])} | {np.mean(windows[0]):.0%} | {np.mean(windows[args.window]):.0%} |")
    if optimised:
        print("\n" + optimisation_table(optimised))
    if args.out is not None:
        write_json(args.out, {"optimised": optimised, "splices": splices})
    return 0


def optimisation_table(optimised: list[dict]) -> str:
    """Per clip one-shot -> optimised relative return and survival, then the medians."""
    lines = ["| clip | one-shot | optimised | survived, one-shot -> optimised | seconds |", "|---|---|---|---|---|"]
    for o in optimised:
        lines.append(f"| {o['clip']} | {o['before']['relative_return']:.2f} | {o['after']['relative_return']:.2f} | "
                     f"{o['before']['normalized_length']:.2f} -> {o['after']['normalized_length']:.2f} | {o['seconds']:.0f} |")
    before = [o["before"]["relative_return"] for o in optimised]
    after = [o["after"]["relative_return"] for o in optimised]
    lines.append(f"\nlatent optimisation on {len(optimised)} failed clips: median relative return {statistics.median(before):.2f} -> "
                 f"{statistics.median(after):.2f}; >= 0.80 after: {sum(a >= 0.8 for a in after)}; better: "
                 f"{sum(a > b for a, b in zip(after, before))}; median normalised length "
                 f"{statistics.median(o['before']['normalized_length'] for o in optimised):.2f} -> "
                 f"{statistics.median(o['after']['normalized_length'] for o in optimised):.2f}; "
                 f"median time {statistics.median(o['seconds'] for o in optimised):.1f} s")
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
