"""A clip's expert simulated in physics from the clip's start: the feedback law
``mu_E(s, t) = a*_t - K_t (s - s*_t)`` closed loop in MuJoCo, no noise (not a replay of its
nominal states).

Where the expert comes from: :func:`npmp_studio.experts.nominal.find_expert` (the work folder's
MPC run and gains, or the shipped nominal with its gains fitted again and cached).

Usage::

    expert = find_expert("deepmimic_walk", work_dir=Path("runs/experts"), nominal_dir=Path("assets/experts"))
    run = simulate_expert(reference, expert)      # ExpertRun: qpos (S, nq), rewards (S - 1,)
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.experts.nominal import find_expert, has_expert, nominal_path
from npmp_studio.experts.stage import Expert
from npmp_studio.sim import ReferenceFeatures, TrackingEnv

# find_expert, has_expert and nominal_path are re-exported: the analysis and app layers reach the
# experts stage through this module only.
__all__ = ["ExpertRun", "find_expert", "has_expert", "nominal_path", "simulate_expert"]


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
