"""Probe (issue 3): the last steps of a clip's shipped nominal planned again by the MPC, against
the shipped expert, the clip's own feedback law (its stored weights) fitted along each nominal.

    OPENBLAS_NUM_THREADS=1 python bench/mpc_tail.py OUT.json CLIP [CLIP ...] [--tail 30] [--variants hold truncate]   # resumable

Why: most stray falls of the locomotion laws on fresh seeds come in the clip's last few steps,
and along the shipped nominals the termination error grows towards the end (e.g. cmu_007_05
median 0.035, 0.06-0.08 over its last 12 steps). In its last windows the MPC plans toward
reference frames past the clip's end, where the reference holds its last frame: the targets
stand still while the body walks on. ``run_expert(past_end="truncate")`` cuts the window at the
last frame instead; ``"hold"`` re-plans the same way as the shipped run (the control: how much a
re-planned tail differs by chance). The MPC restarts from the shipped nominal's state ``tail``
steps before the end, with the shipped plan as warm start and the record's MPC settings; the
new nominal is the shipped one up to there and the re-planned tail after.

Each law runs at noise 0.1 on ``--selection-rollouts`` seeds from 1000 and at both noise levels
on ``--fresh-rollouts`` seeds from ``--fresh-seed`` (4000), the seeds the per-clip rule reads
(``bench/apply_variant.py``). The nominals go to ``runs/mpc_tail/<variant>/<clip>.npz``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from npmp_studio.clips.build import write_json_atomic
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import evaluate
from npmp_studio.experts.ilqr import ILQRConfig
from npmp_studio.experts.mpc import run_expert
from npmp_studio.experts.nominal import find_expert, load_nominal
from npmp_studio.experts.stage import NOISE_LEVELS, atomic_savez
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES, REPO_ROOT

SHIPPED_NOMINALS = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
SELECTION_SEED = 1000
SELECTION_NOISE = 0.1


def replan_tail(clip: str, tail: int, past_end: str) -> dict:
    """The shipped nominal with its last ``tail`` steps planned again; written beside the others."""
    library = ClipLibrary(DEFAULT_REFERENCES)
    reference, extras = library.load(clip), library.extras(clip)
    record = {r["clip"]: r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())}[clip]
    config = ILQRConfig(**record["mpc_settings"]) if record.get("mpc_settings") else ILQRConfig()
    states, controls = load_nominal(SHIPPED_NOMINALS, clip)
    first = len(controls) - tail
    if first <= 0:
        raise ValueError(f"{clip}: tail of {tail} steps is not shorter than its {len(controls)}-step nominal")
    started = time.perf_counter()
    run = run_expert(reference, extras["ctrl"].astype(float), extras["act0"].astype(float), config,
                     first_step=first, first_state=states[first].astype(float),
                     first_plan=controls[first : first + config.horizon].astype(float), past_end=past_end)
    out = {"past_end": past_end, "tail": tail, "mpc_seconds": round(time.perf_counter() - started, 1),
           "reached_end": run.survived_steps == len(controls),
           "tail_mean_reward": round(float(np.mean(run.rewards)), 4)}
    if not out["reached_end"]:
        return out
    with np.load(SHIPPED_NOMINALS / f"{clip}.npz") as shipped:
        arrays = {name: shipped[name] for name in shipped.files}
    arrays["states"] = np.concatenate([states[:first], run.states]).astype(np.float32)
    arrays["controls"] = np.concatenate([controls[:first], run.controls]).astype(np.float16)
    nominal_dir = REPO_ROOT / "runs" / "mpc_tail" / past_end
    atomic_savez(nominal_dir / f"{clip}.npz", **arrays)
    out["nominal"] = str(nominal_dir / f"{clip}.npz")
    return out


def falls(clip: str, nominal_dir: Path, work_dir: Path, selection: int, fresh: int, fresh_seed: int) -> dict:
    """The clip's own law (its stored weights) along this nominal: falls on the selection and fresh seeds."""
    expert, _ = find_expert(clip, work_dir=work_dir, nominal_dir=nominal_dir)
    reference = ClipLibrary(DEFAULT_REFERENCES).load(clip)
    states, controls = load_nominal(nominal_dir, clip)
    run = lambda noise, n, seed: round(evaluate(reference, expert.policy, controls, states[0], noise, n, seed=seed).fall_rate * n)
    return {"selection": run(SELECTION_NOISE, selection, SELECTION_SEED),
            "fresh": {str(noise): run(noise, fresh, fresh_seed) for noise in NOISE_LEVELS}}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("clips", nargs="+")
    parser.add_argument("--tail", type=int, default=30)
    parser.add_argument("--variants", nargs="+", default=["hold", "truncate"], choices=["hold", "truncate"])
    parser.add_argument("--selection-rollouts", type=int, default=200)
    parser.add_argument("--fresh-rollouts", type=int, default=100)
    parser.add_argument("--fresh-seed", type=int, default=4000)
    args = parser.parse_args(argv)
    if args.tail < 1:
        parser.error(f"--tail must be at least 1, got {args.tail}")
    results = json.loads(args.out.read_text()) if args.out.is_file() else []
    done = {r["clip"] for r in results}
    counts = dict(selection=args.selection_rollouts, fresh=args.fresh_rollouts, fresh_seed=args.fresh_seed)
    for clip in args.clips:
        if clip in done:
            continue
        result = {"clip": clip, "seeds": counts,
                  "shipped": falls(clip, SHIPPED_NOMINALS, REPO_ROOT / "runs" / "experts", **counts)}
        for variant in args.variants:
            tail = replan_tail(clip, args.tail, variant)
            if tail["reached_end"]:
                work = REPO_ROOT / "runs" / "mpc_tail" / f"work_{variant}"
                tail.update(falls(clip, Path(tail["nominal"]).parent, work, **counts))
            result[variant] = tail
        print(json.dumps(result), flush=True)
        results.append(result)
        write_json_atomic(args.out, results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
