"""Latent optimisation speed: one ~4 s clip (cmu_007_05, 137 control steps) optimised by eq. 10
alone and with the default relabelling rounds, against one physics rollout of the decoder on the
same clip, side by side.

    python bench/bench_latent_opt.py [--model models/npmp.pt] [--clip cmu_007_05] [--repeats 3]

Target (issue 5): <= 5 s for the optimisation on this 2-core machine. Reports the median of the
repeats: eq. 10's fit (demonstration states observed, encoder latents, Adam iterations), a
closed-loop rollout, their ratio, and once the whole default optimisation (``optimise_clip``:
the fit, the relabelling rounds, each run in physics, the search in physics).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def main() -> None:
    import torch

    from npmp_studio.analysis.optimise import OptimiseConfig, expert_demonstration, optimise_latents
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_MODEL, DEFAULT_REFERENCES
    from npmp_studio.model.imitation import encode_reference, imitate, make_env
    from npmp_studio.model.train import load_model

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=str(DEFAULT_MODEL))
    parser.add_argument("--clip", default="cmu_007_05")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model, _, _ = load_model(args.model)
    reference = ClipLibrary(DEFAULT_REFERENCES).load(args.clip)
    nominal = DEFAULT_EXPERTS_SUMMARY.parent / "experts" / f"{args.clip}.npz"
    optimise_s, rollout_s = [], []
    for _ in range(args.repeats):
        started = time.perf_counter()
        env = make_env(reference)
        initial = encode_reference(model, env)
        demo = expert_demonstration(reference, nominal)
        latents, before, after = optimise_latents(model, demo, initial, OptimiseConfig())
        optimise_s.append(time.perf_counter() - started)
        started = time.perf_counter()
        imitate(model, env, latents)
        rollout_s.append(time.perf_counter() - started)
    opt, roll = statistics.median(optimise_s), statistics.median(rollout_s)
    print(f"clip {args.clip}: {len(latents)} steps ({len(latents) * reference.dt_s:.1f} s), torch threads {args.threads}")
    print(f"latent optimisation, eq. 10: {opt:.2f} s (action error {before:.3f} -> {after:.3f}); target <= 5 s: {'met' if opt <= 5 else 'NOT met'}")
    print(f"one decoder rollout in physics: {roll:.2f} s; optimisation / rollout = {opt / roll:.1f}")
    default = OptimiseConfig()
    if default.relabel_rounds:
        from npmp_studio.analysis.optimise import optimise_clip
        from npmp_studio.model.imitation import expert_returns

        started = time.perf_counter()
        result = optimise_clip(model, DEFAULT_REFERENCES, args.clip, nominal.parent, expert_returns(DEFAULT_EXPERTS_SUMMARY).get(args.clip), default)
        whole = time.perf_counter() - started
        print(f"default optimisation ({default.relabel_rounds} relabelling rounds, {default.search_rounds} search rounds, "
              f"{default.wide_search_rounds} wide search rounds if it still falls, "
              f"gains: {result['gains']}): {whole:.1f} s = "
              f"{whole / roll:.0f} rollouts; relative return {result['before']['relative_return']} -> {result['after']['relative_return']}")


if __name__ == "__main__":
    main()
