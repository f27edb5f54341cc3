"""LFPC data (the paper's eq. 8-9): the expert's nominal with its feedback Jacobians, and
perturbed copies of it whose targets come from the linear feedback law.

``mu_E(s*_t + ds, t) = a*_t + J_t ds`` with ``J_t = -K_t`` (the TVLQR gains). Perturbations
``ds`` (tangent space of qpos, qvel, act) are drawn from a fixed marginal: a per-dimension
Gaussian whose scale is the robust spread (1.4826 x median absolute deviation) of the states
that noisy rollouts of the expert visit around the nominal, before any termination. Each
perturbed state is observed as the environment would see it (proprioception and the reference
features relative to the perturbed body), so the encoder inputs are perturbed too.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.datasets.bc import RolloutConfig, roll_out
from npmp_studio.datasets.features import feature_sizes, split_observation
from npmp_studio.experts.stage import Expert
from npmp_studio.sim import ReferenceFeatures, TrackingEnv


@dataclass(frozen=True)
class LFPCConfig:
    perturbations: int = 8
    """Perturbed copies of the nominal stored per step (the trainer draws 5 per subsequence)."""
    estimate_rollouts: int = 5
    """Noisy rollouts that estimate the perturbation marginal."""
    noise_std: float = 0.1
    seed: int = 0


@dataclass
class LFPCData:
    proprio: np.ndarray
    """(P + 1, S, 224); copy 0 is the unperturbed nominal."""
    reference: np.ndarray
    """(P + 1, S, 1085)."""
    target: np.ndarray
    """(P + 1, S, 56): ``a*_t + J_t ds`` clipped to [-1, 1]."""
    perturbation: np.ndarray
    """(P + 1, S, nx) the ds used."""
    nominal_action: np.ndarray
    jacobian: np.ndarray
    """(S, 56, nx) ``J_t``."""
    perturbation_std: np.ndarray
    """(nx,) the marginal's scale."""


def tangent_deviation(model: mujoco.MjModel, state: np.ndarray, nominal: np.ndarray) -> np.ndarray:
    nq, nv = model.nq, model.nv
    dq = np.zeros(nv)
    mujoco.mj_differentiatePos(model, dq, 1.0, nominal[:nq], state[:nq])
    return np.concatenate([dq, state[nq : nq + nv] - nominal[nq : nq + nv], state[nq + nv :] - nominal[nq + nv :]])


def perturbation_scale(reference: ReferenceTrajectory, expert: Expert, config: LFPCConfig, model: mujoco.MjModel) -> np.ndarray:
    """Per-dimension robust spread of (visited state - nominal state) under action noise."""
    rollouts = roll_out(reference, expert, RolloutConfig(rollouts=config.estimate_rollouts, noise_std=config.noise_std,
                                                         random_start_fraction=0.0, seed=config.seed + 7919))
    deviations = np.array([tangent_deviation(model, s.astype(float), expert.policy.states[t])
                           for s, t in zip(rollouts.state, rollouts.time_step)])
    centred = np.abs(deviations - np.median(deviations, axis=0))
    return 1.4826 * np.median(centred, axis=0)


def lfpc_data(reference: ReferenceTrajectory, expert: Expert, config: LFPCConfig = LFPCConfig()) -> LFPCData:
    env = TrackingEnv(ReferenceFeatures.from_trajectory(reference))
    model = env.model
    nq, nv = model.nq, model.nv
    steps = min(expert.steps, env.last_step)
    scale = perturbation_scale(reference, expert, config, model)
    rng = np.random.default_rng(config.seed)
    policy = expert.policy
    copies = config.perturbations + 1
    proprio_size, reference_size = feature_sizes(env)
    proprio = np.zeros((copies, steps, proprio_size), np.float32)
    ref = np.zeros((copies, steps, reference_size), np.float32)
    target = np.zeros((copies, steps, model.nu), np.float32)
    perturbation = np.zeros((copies, steps, 2 * nv + model.na), np.float32)
    env.reset(0)
    qpos = np.zeros(nq)
    for t in range(steps):
        nominal = policy.states[t]
        last_control = policy.controls[t - 1] if t > 0 else np.zeros(model.nu)
        for c in range(copies):
            ds = np.zeros(len(scale)) if c == 0 else scale * rng.standard_normal(len(scale))
            qpos[:] = nominal[:nq]
            mujoco.mj_integratePos(model, qpos, ds[:nv], 1.0)
            act = np.clip(nominal[nq + nv :] + ds[2 * nv :], -1.0, 1.0)
            ds[2 * nv :] = act - nominal[nq + nv :]
            env.place(qpos, nominal[nq : nq + nv] + ds[nv : 2 * nv], act, t, last_control)
            proprio[c, t], ref[c, t] = split_observation(env)
            target[c, t] = np.clip(policy.controls[t] - policy.gains[t] @ ds, -1.0, 1.0)
            perturbation[c, t] = ds
    return LFPCData(proprio, ref, target, perturbation, policy.controls[:steps].astype(np.float32),
                    (-policy.gains[:steps]).astype(np.float32), scale.astype(np.float32))
