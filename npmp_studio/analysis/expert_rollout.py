"""A clip's expert simulated in physics from the clip's start: the feedback law
``mu_E(s, t) = a*_t - K_t (s - s*_t)`` closed loop in MuJoCo, no noise (not a replay of its
nominal states).

Where the expert comes from: :func:`npmp_studio.experts.stage.load_expert` reads the MPC run
and its TVLQR gains from the experts' work folder (``runs/experts``, written by
``npmp-studio experts``; 4 MB a clip, not shipped). Without that folder (a fresh checkout) the
gains are fitted again along the shipped nominal (``assets/experts/<clip>.npz``) with the
experts stage's own functions: the same law, seconds per clip instead of a file read (about
0.15 s per control step on 2 cores). Fitted gains are kept in ``<work folder>/fitted_gains/``
(float32, ~5 MB a 4 s clip, keyed by the nominal file's hash), so a clip pays the fit once.

Usage::

    expert = find_expert("deepmimic_walk", work_dir=Path("runs/experts"), nominal_dir=Path("assets/experts"))
    run = simulate_expert(reference, expert)      # ExpertRun: qpos (S, nq), rewards (S - 1,)
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.experts.feedback import FeedbackConfig, FeedbackPolicy, linearise, lqr_gains, sanitise_jacobians
from npmp_studio.experts.stage import Expert, load_expert
from npmp_studio.humanoid import load_humanoid
from npmp_studio.sim import ReferenceFeatures, TrackingEnv


@dataclass(frozen=True)
class ExpertRun:
    """The expert's simulated run on one clip."""

    clip: str
    qpos: np.ndarray
    """(survived + 1, nq) the simulated walker, frame ``i`` after ``i`` control steps."""
    rewards: np.ndarray
    """(steps run,) tracking reward per step."""
    survived_steps: int
    total_steps: int
    gains_source: str
    """``"work folder"`` (load_expert) or ``"fitted along the nominal"``."""


def nominal_path(nominal_dir: Path, clip: str) -> Path:
    return Path(nominal_dir) / f"{clip}.npz"


def has_expert(clip: str, *, work_dir: Path, nominal_dir: Path) -> bool:
    """Whether ``clip`` has an expert: its gains in the work folder or its shipped nominal."""
    work = Path(work_dir)
    in_work = (work / f"{clip}.npz").is_file() and (work / "feedback" / f"{clip}.npz").is_file()
    return in_work or nominal_path(nominal_dir, clip).is_file()


def find_expert(clip: str, *, work_dir: Path, nominal_dir: Path) -> tuple[Expert, str]:
    """The expert of ``clip`` and where its gains came from; FileNotFoundError without one."""
    try:
        return load_expert(work_dir, clip), "work folder"
    except FileNotFoundError:
        pass
    path = nominal_path(nominal_dir, clip)
    if not path.is_file():
        raise FileNotFoundError(f"{clip!r} has no expert: no gains under {work_dir} and no nominal {path}")
    with np.load(path) as nominal:
        states, controls = nominal["states"].astype(float), nominal["controls"].astype(float)
    digest = hashlib.sha1(path.read_bytes()).hexdigest()
    cache = Path(work_dir) / "fitted_gains" / f"{clip}.npz"
    gains = _cached_gains(cache, digest, len(controls))
    source = "fitted along the nominal (cached)"
    if gains is None:
        body = load_humanoid()
        a, b, _ = sanitise_jacobians(*linearise(body, states[:-1], controls))
        # float32 as stored, so a fresh fit and a cached one give the same law
        gains = lqr_gains(body, a, b, FeedbackConfig()).astype(np.float32)
        _store_gains(cache, digest, gains)
        source = "fitted along the nominal"
    policy = FeedbackPolicy(states[:-1], controls, gains.astype(float))
    return Expert(clip, {"clip": clip}, policy), source


def _cached_gains(cache: Path, digest: str, steps: int) -> np.ndarray | None:
    """The cached gains if they were fitted on this nominal; None otherwise (or unreadable)."""
    try:
        with np.load(cache) as stored:
            if str(stored["nominal_sha1"]) == digest and len(stored["gains"]) == steps:
                return stored["gains"]
    except (OSError, KeyError, ValueError):
        pass
    return None


def _store_gains(cache: Path, digest: str, gains: np.ndarray) -> None:
    """Atomically (a temporary file renamed); a cache that cannot be written is skipped."""
    try:
        cache.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(dir=cache.parent, suffix=".npz")
        with os.fdopen(handle, "wb") as stream:
            np.savez(stream, gains=gains, nominal_sha1=np.array(digest))
        os.replace(temporary, cache)
    except OSError:
        pass


def simulate_expert(reference: ReferenceTrajectory, expert: Expert, *, gains_source: str = "") -> ExpertRun:
    """The expert's feedback law closed loop from its first state, until the clip (or its
    nominal) ends or the tracking task's termination fires."""
    env = TrackingEnv(ReferenceFeatures.from_trajectory(reference))  # the experts' own setting
    policy = expert.policy
    nq, nv = env.model.nq, env.model.nv
    start = policy.states[0]
    env.reset(0)
    env.data.qpos[:], env.data.qvel[:], env.data.act[:] = start[:nq], start[nq : nq + nv], start[nq + nv :]
    mujoco.mj_forward(env.model, env.data)
    steps = min(expert.steps, env.last_step)
    qpos, rewards, survived = [env.data.qpos.copy()], [], 0
    for t in range(steps):
        result = env.step(policy.action(env.model, env.data, t))
        rewards.append(result.reward)
        qpos.append(env.data.qpos.copy())
        if result.failed:
            break
        survived = t + 1
    return ExpertRun(reference.name, np.asarray(qpos), np.asarray(rewards), survived, steps, gains_source)
