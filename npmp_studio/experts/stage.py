"""Experts over a references library: MPC, feedback gains, noise evaluation; resumable.

Per clip (cached in ``<work_dir>/<clip>.npz``, written atomically): the iLQR MPC run from the
clip start, TVLQR gains along what it executed, and 20 rollouts per noise level of the feedback
policy and of the open-loop controls. ``assets/experts.json`` gets one record per clip done
(``{clip, category, normalized_length, mean_reward, noise: {"0.05": {fall_rate, mean_reward},
"0.1": ...}, open_loop: {...}}``); each nominal (states float32, controls float16) goes to
``assets/experts/<clip>.npz`` for the later stages.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import FeedbackConfig, FeedbackPolicy, evaluate, linearise, lqr_gains
from npmp_studio.experts.ilqr import ILQRConfig
from npmp_studio.experts.mpc import run_expert
from npmp_studio.humanoid import load_humanoid

NOISE_LEVELS = (0.05, 0.1)


@dataclass(frozen=True)
class ExpertConfig:
    mpc: ILQRConfig = ILQRConfig()
    feedback: FeedbackConfig = FeedbackConfig()
    rollouts: int = 20
    max_steps: int | None = None
    """Stop the MPC after this many steps (small runs for tests); None: the whole clip."""


def _atomic_savez(path: Path, **arrays) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    os.close(handle)
    with open(temp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(temp, path)


def expert_for_clip(library_path: str | Path, name: str, config: ExpertConfig = ExpertConfig()) -> dict:
    """Run, fit and evaluate one clip's expert; returns its record and arrays."""
    library = ClipLibrary(library_path)
    reference = library.load(name)
    extras = library.extras(name)
    run = run_expert(reference, extras["ctrl"].astype(float), extras["act0"].astype(float), config.mpc, max_steps=config.max_steps)
    record = {
        "clip": name,
        "category": reference.info.category,
        "normalized_length": round(run.normalized_length, 4),
        "mean_reward": round(float(np.mean(run.rewards)), 4),
        "mpc_wall_s": round(run.wall_s, 1),
    }
    survived = max(run.survived_steps, 1)
    states, controls = run.states[: survived + 1], run.controls[:survived]
    a, b = linearise(load_humanoid(), states[:-1], controls)
    gains = lqr_gains(load_humanoid(), a, b, config.feedback)
    policy = FeedbackPolicy(states[:-1], controls, gains)
    record["noise"], record["open_loop"] = {}, {}
    for noise in NOISE_LEVELS:
        closed = evaluate(reference, policy, controls, states[0], noise, config.rollouts)
        opened = evaluate(reference, policy, controls, states[0], noise, config.rollouts, feedback=False)
        record["noise"][str(noise)] = {"fall_rate": closed.fall_rate, "mean_reward": round(closed.mean_reward, 4)}
        record["open_loop"][str(noise)] = {"fall_rate": opened.fall_rate, "mean_reward": round(opened.mean_reward, 4)}
    return {"record": record, "states": states, "controls": controls, "gains": gains}


def _work(job) -> str:
    library_path, name, cache, config = job
    result = expert_for_clip(library_path, name, config)
    _atomic_savez(Path(cache), record=json.dumps(result["record"]), states=result["states"],
                  controls=result["controls"], gains=result["gains"].astype(np.float32))
    return name


def build_experts(
    library_path: str | Path,
    summary_path: str | Path,
    nominal_dir: str | Path,
    *,
    work_dir: str | Path,
    names: list[str],
    config: ExpertConfig = ExpertConfig(),
    workers: int = 1,
    progress: bool = True,
) -> list[dict]:
    """Experts for ``names`` (those already in ``work_dir`` are reused); writes the summary of
    every clip done so far and their nominals."""
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    todo = [n for n in names if not (work_dir / f"{n}.npz").is_file()]
    jobs = [(str(library_path), n, str(work_dir / f"{n}.npz"), config) for n in todo]
    if workers > 1 and len(jobs) > 1:
        import multiprocessing

        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            for _ in tqdm(pool.imap_unordered(_work, jobs), total=len(jobs), desc="experts", unit="clip", disable=not progress):
                pass
    else:
        for job in tqdm(jobs, desc="experts", unit="clip", disable=not progress):
            _work(job)
    records = []
    for cache in sorted(work_dir.glob("*.npz")):
        with np.load(cache) as data:
            records.append(json.loads(str(data["record"])))
            _atomic_savez(Path(nominal_dir) / cache.name, states=data["states"].astype(np.float32),
                          controls=data["controls"].astype(np.float16))
    handle, temp = tempfile.mkstemp(dir=Path(summary_path).parent, suffix=".tmp")
    with os.fdopen(handle, "w") as f:
        json.dump(records, f, indent=1)
    os.replace(temp, summary_path)
    return records
