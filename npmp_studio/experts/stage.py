"""Experts over a references library: MPC, feedback gains, noise evaluation; resumable.

Two cached stages per clip, each written atomically so a killed run resumes where it stopped:

- ``<work_dir>/<clip>.npz``: the iLQR MPC run from the clip start (what it executed: states,
  controls; the slow part, minutes per clip);
- ``<work_dir>/feedback/<clip>.npz``: the TVLQR gains along that run and 20 rollouts per noise
  level of the feedback policy and of the open-loop controls, keyed by the feedback settings (a
  change refits the gains without rerunning the MPC).

``assets/experts.json`` gets one record per clip done (``{clip, category, normalized_length,
mean_reward, noise: {"0.05": {fall_rate, mean_reward}, "0.1": ...}, open_loop: {...}, working}``);
each nominal (states float32, controls float16) goes to ``assets/experts/<clip>.npz`` for the later
stages. The gains (4 MB a clip) stay in the work folder, read by :func:`load_expert`.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.experts.feedback import FeedbackConfig, FeedbackPolicy, evaluate, linearise, lqr_gains, sanitise_jacobians
from npmp_studio.experts.ilqr import ILQRConfig
from npmp_studio.experts.mpc import run_expert
from npmp_studio.humanoid import load_humanoid
from npmp_studio.parallel import run_jobs

NOISE_LEVELS = (0.05, 0.1)
FEEDBACK_VERSION = 2
"""Bumped when the feedback law or its evaluation changes (2: contact-straddling Jacobians
replaced); cached feedback of another version is refitted."""


@dataclass(frozen=True)
class ExpertConfig:
    mpc: ILQRConfig = field(default_factory=ILQRConfig)
    feedback: FeedbackConfig = field(default_factory=FeedbackConfig)
    rollouts: int = 20
    max_steps: int | None = None
    """Stop the MPC after this many steps (small runs for tests); None: the whole clip."""

    def mpc_key(self) -> str:
        text = json.dumps({"mpc": asdict(self.mpc), "max_steps": self.max_steps}, sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:12]

    def feedback_key(self) -> str:
        text = json.dumps({"version": FEEDBACK_VERSION, "mpc": self.mpc_key(), "feedback": asdict(self.feedback),
                           "rollouts": self.rollouts}, sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:12]


def atomic_savez(path: Path, **arrays) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    os.close(handle)
    with open(temp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(temp, path)


def mpc_for_clip(library_path: str | Path, name: str, config: ExpertConfig) -> dict:
    """The MPC run of one clip: its record (no noise yet), executed states and controls."""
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
    return {"record": record, "states": run.states[: survived + 1], "controls": run.controls[:survived]}


def feedback_for_clip(library_path: str | Path, name: str, mpc_record: dict, states: np.ndarray, controls: np.ndarray,
                      config: ExpertConfig) -> dict:
    """TVLQR gains along the MPC run and the noise evaluation against open loop."""
    reference = ClipLibrary(library_path).load(name)
    body = load_humanoid()
    a, b, replaced = sanitise_jacobians(*linearise(body, states[:-1], controls))
    gains = lqr_gains(body, a, b, config.feedback)
    policy = FeedbackPolicy(states[:-1], controls, gains)
    record = {key: mpc_record[key] for key in ("clip", "category", "normalized_length", "mean_reward", "mpc_wall_s")}
    record["noise"], record["open_loop"] = {}, {}
    for noise in NOISE_LEVELS:
        closed = evaluate(reference, policy, controls, states[0], noise, config.rollouts)
        opened = evaluate(reference, policy, controls, states[0], noise, config.rollouts, feedback=False)
        record["noise"][str(noise)] = {"fall_rate": closed.fall_rate, "mean_reward": round(closed.mean_reward, 4)}
        record["open_loop"][str(noise)] = {"fall_rate": opened.fall_rate, "mean_reward": round(opened.mean_reward, 4)}
    # An expert whose MPC did not reach the clip's end is kept and marked: its nominal is
    # truncated and the datasets stage skips it.
    record["working"] = record["normalized_length"] >= 1.0
    record["jacobian_steps_replaced"] = replaced
    return {"record": record, "gains": gains}


def _mpc_job(job) -> str:
    library_path, name, cache, config = job
    result = mpc_for_clip(library_path, name, config)
    atomic_savez(Path(cache), record=json.dumps(result["record"]), key=config.mpc_key(), states=result["states"], controls=result["controls"])
    return name


def _feedback_job(job) -> str:
    library_path, name, mpc_cache, cache, config = job
    with np.load(mpc_cache) as mpc:
        mpc_record, states, controls = json.loads(str(mpc["record"])), mpc["states"], mpc["controls"]
    result = feedback_for_clip(library_path, name, mpc_record, states, controls, config)
    atomic_savez(Path(cache), record=json.dumps(result["record"]), key=config.feedback_key(), gains=result["gains"].astype(np.float32))
    return name


def _cache_current(path: Path, key: str) -> bool:
    if not path.is_file():
        return False
    try:
        with np.load(path) as cached:
            return "key" in cached and str(cached["key"]) == key
    except (OSError, ValueError):
        return False  # a file cut short by a kill: redo it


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
    ray_address: str | None = None,
) -> list[dict]:
    """Experts for ``names`` (stages already in ``work_dir`` are reused); writes the summary of
    every clip done so far and their nominals. ``ray_address``: run the clips as tasks on a Ray
    cluster instead of local worker processes."""
    work_dir = Path(work_dir)
    feedback_dir = work_dir / "feedback"
    feedback_dir.mkdir(parents=True, exist_ok=True)
    mpc_key = config.mpc_key()
    mpc_jobs = [(str(library_path), n, str(work_dir / f"{n}.npz"), config) for n in names
                if not _cache_current(work_dir / f"{n}.npz", mpc_key)]
    run_jobs(_mpc_job, mpc_jobs, workers=workers, desc="experts: MPC", progress=progress, ray_address=ray_address)
    key = config.feedback_key()
    # Clips of this run and earlier ones, as long as their MPC is of the current settings.
    done = sorted(p.stem for p in work_dir.glob("*.npz") if _cache_current(p, mpc_key))
    feedback_jobs = [(str(library_path), n, str(work_dir / f"{n}.npz"), str(feedback_dir / f"{n}.npz"), config)
                     for n in done if not _cache_current(feedback_dir / f"{n}.npz", key)]
    run_jobs(_feedback_job, feedback_jobs, workers=workers, desc="experts: feedback and noise", progress=progress,
             ray_address=ray_address)
    records = []
    for name in done:
        with np.load(feedback_dir / f"{name}.npz") as fitted:
            records.append(json.loads(str(fitted["record"])))
        with np.load(work_dir / f"{name}.npz") as mpc:
            atomic_savez(Path(nominal_dir) / f"{name}.npz", states=mpc["states"].astype(np.float32),
                         controls=mpc["controls"].astype(np.float16))
    handle, temp = tempfile.mkstemp(dir=Path(summary_path).parent, suffix=".tmp")
    with os.fdopen(handle, "w") as f:
        json.dump(records, f, indent=1)
    os.replace(temp, summary_path)
    return records


@dataclass(frozen=True)
class Expert:
    """One clip's expert as the datasets need it: ``mu_E(s, t) = a*_t - K_t (s - s*_t)``."""

    clip: str
    record: dict
    policy: FeedbackPolicy

    @property
    def steps(self) -> int:
        return len(self.policy.controls)


def load_expert(work_dir: str | Path, name: str) -> Expert:
    """The fitted expert of ``name`` from an experts work folder (see :func:`build_experts`)."""
    work_dir = Path(work_dir)
    mpc_path, feedback_path = work_dir / f"{name}.npz", work_dir / "feedback" / f"{name}.npz"
    for path in (mpc_path, feedback_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no expert for clip {name!r} (run `npmp-studio experts --clip {name}` first)")
    with np.load(mpc_path) as mpc, np.load(feedback_path) as fitted:
        states, controls = mpc["states"].astype(float), mpc["controls"].astype(float)
        gains, record = fitted["gains"].astype(float), json.loads(str(fitted["record"]))
    return Expert(name, record, FeedbackPolicy(states[:-1], controls, gains))
