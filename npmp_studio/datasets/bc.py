"""Behavioural-cloning data (DART-like, as MoCapAct): the expert executed under action noise.

Each rollout starts on the expert's nominal state at the clip start or at a random step, runs
``mu_E(s, t) + noise`` until the clip ends or dm_control's termination fires, and logs per step
the proprioception, the reference features, the physics state, the expert's mean action
``mu_E(s_t, t)`` (the cloning target) and the noisy action it executed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.datasets.features import physics_state, split_observation
from npmp_studio.experts.stage import Expert
from npmp_studio.sim import ReferenceFeatures, TrackingEnv


@dataclass(frozen=True)
class RolloutConfig:
    rollouts: int = 100
    """Per expert (MoCapAct's count)."""
    noise_std: float = 0.1
    """I.i.d. Gaussian action noise (MoCapAct's)."""
    random_start_fraction: float = 0.5
    """Share of the rollouts that start at a uniformly random nominal step instead of the start."""
    seed: int = 0


@dataclass
class Rollouts:
    """One expert's rollouts, steps concatenated; ``episode_start[e]`` indexes the first step of
    episode ``e``."""

    proprio: np.ndarray
    reference: np.ndarray
    state: np.ndarray
    time_step: np.ndarray
    mean_action: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    episode_start: np.ndarray
    episode_length: np.ndarray
    episode_start_step: np.ndarray
    episode_seed: np.ndarray
    episode_failed: np.ndarray


def start_on_nominal(env: TrackingEnv, expert: Expert, step: int) -> None:
    """Reset the environment onto the expert's nominal state at ``step``."""
    body = env.body
    state = expert.policy.states[step]
    last_control = expert.policy.controls[step - 1] if step > 0 else np.zeros(env.model.nu)
    env.reset(0)
    env.place(state[: body.nq], state[body.nq : body.nq + body.nv], state[body.nq + body.nv :], step, last_control)


StepRule = Callable[[TrackingEnv, int, np.ndarray, np.ndarray, np.random.Generator], tuple[np.ndarray, np.ndarray, np.ndarray]]
"""``(env, t, proprio, reference features, rng) -> (reference features to log, label, action
to execute)``: what one logged step records and does."""


def collect_episodes(env: TrackingEnv, expert: Expert, *, rollouts: int, random_start_fraction: float, seed: int,
                     step_rule: StepRule, start: Callable[[TrackingEnv, int], None] | None = None) -> Rollouts:
    """Episodes from the clip start or (the last ``random_start_fraction``) from a random
    nominal step, each until the clip ends or the termination fires; ``step_rule`` decides
    each step. ``start(env, step)`` places the body (default: on the expert's nominal)."""
    start = start or (lambda e, step: start_on_nominal(e, expert, step))
    steps = min(expert.steps, env.last_step)
    columns: dict[str, list] = {k: [] for k in ("proprio", "reference", "state", "time_step", "mean_action", "action", "reward")}
    starts, lengths, start_steps, seeds, failed = [], [], [], [], []
    for episode in range(rollouts):
        episode_seed = seed * 1_000_003 + episode
        rng = np.random.default_rng(episode_seed)
        random_start = episode >= round(rollouts * (1.0 - random_start_fraction))
        first = int(rng.integers(0, max(steps - 10, 1))) if random_start else 0
        start(env, first)
        starts.append(len(columns["reward"]))
        start_steps.append(first)
        seeds.append(episode_seed)
        fell = False
        for t in range(first, steps):
            proprio, ref = split_observation(env)
            logged_ref, label, action = step_rule(env, t, proprio, ref, rng)
            columns["proprio"].append(proprio)
            columns["reference"].append(logged_ref)
            columns["state"].append(physics_state(env).astype(np.float32))
            columns["time_step"].append(t)
            columns["mean_action"].append(label.astype(np.float32))
            columns["action"].append(action.astype(np.float32))
            result = env.step(action)
            columns["reward"].append(np.float32(result.reward))
            if result.failed:
                fell = True
                break
        lengths.append(len(columns["reward"]) - starts[-1])
        failed.append(fell)
    arrays = {k: np.asarray(v) for k, v in columns.items()}
    arrays["time_step"] = arrays["time_step"].astype(np.int32)
    return Rollouts(**arrays, episode_start=np.asarray(starts, np.int64), episode_length=np.asarray(lengths, np.int64),
                    episode_start_step=np.asarray(start_steps, np.int64), episode_seed=np.asarray(seeds, np.int64),
                    episode_failed=np.asarray(failed, bool))


def roll_out(reference: ReferenceTrajectory, expert: Expert, config: RolloutConfig) -> Rollouts:
    """The expert under i.i.d. action noise; the label is its mean action."""
    env = TrackingEnv(ReferenceFeatures.from_trajectory(reference))

    def noisy_expert(env: TrackingEnv, t: int, proprio: np.ndarray, ref: np.ndarray, rng: np.random.Generator):
        mean = expert.policy.action(env.model, env.data, t)
        return ref, mean, np.clip(mean + config.noise_std * rng.standard_normal(mean.shape), -1.0, 1.0)

    return collect_episodes(env, expert, rollouts=config.rollouts, random_start_fraction=config.random_start_fraction,
                            seed=config.seed, step_rule=noisy_expert)
