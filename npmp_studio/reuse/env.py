"""A task for the walker as a gymnasium environment whose action is either the NPMP's latent
(the frozen decoder turns it into joint controls inside the step) or the joint controls
themselves (the raw-action baseline).

Physics is the tracking environment's: the same compiled humanoid, 6 substeps of 5 ms per
0.03 s control step stepped as dm_control does, no force on the root. An episode starts on the
first frame of a training clip (a walker in motion, its actuators holding that pose) and ends
when the root drops below ``fallen_height_m``, the physics diverges, or ``episode_s`` passes.

Observation: the 224 proprioceptive features normalised by the shipped model's statistics,
then the task's features (see :mod:`npmp_studio.reuse.tasks`).

Usage::

    env = HumanoidTaskEnv(ReuseEnvConfig(task="speed"), starts, decoder=load_decoder(model_path))
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import gymnasium as gym
import mujoco
import numpy as np
import torch

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.humanoid import CONTROL_DT_S, PHYSICS_DT_S, Humanoid, load_humanoid
from npmp_studio.model.imitation import make_env
from npmp_studio.model.networks import NPMP
from npmp_studio.model.train import load_model
from npmp_studio.reuse.tasks import Task, make_task
from npmp_studio.sim.observations import PROPRIOCEPTION, Observer


@dataclass(frozen=True)
class ReuseEnvConfig:
    task: Literal["go_to_target", "speed"] = "go_to_target"
    action_space: Literal["latent", "raw"] = "latent"
    latent_scale: float = 2.0
    """The policy's actions in [-1, 1] times this are the latent: the AR(1) prior's marginal is
    N(0, I), so +-2 covers 95% of what the decoder was trained on."""
    episode_s: float = 10.0
    fallen_height_m: float = 0.5
    """Root (pelvis) height below which the walker has fallen; it stands at about 0.95 m."""


@dataclass(frozen=True)
class StartState:
    clip: str
    qpos: np.ndarray
    qvel: np.ndarray
    act: np.ndarray


def start_states(library_path: str | Path, clips: list[str]) -> list[StartState]:
    """The first frame of each clip, actuators holding it, as the one-shot evaluation starts."""
    library = ClipLibrary(library_path)
    starts = []
    for name in clips:
        env = make_env(library.load(name))
        env.reset(0)
        starts.append(StartState(name, env.data.qpos.copy(), env.data.qvel.copy(), env.data.act.copy()))
    if not starts:
        raise ValueError(f"{library_path}: no start clips given")
    return starts


class FrozenDecoder:
    """pi(a | s, z)'s mean with the weights frozen; also the model's proprio normaliser."""

    def __init__(self, model: NPMP):
        self.model = model.eval()
        for parameter in self.model.parameters():
            parameter.requires_grad_(False)
        self.latent_size = model.config.latent_size

    @torch.no_grad()
    def action(self, proprio: np.ndarray, latent: np.ndarray) -> np.ndarray:
        out = self.model.decode(torch.from_numpy(proprio.astype(np.float32))[None],
                                torch.from_numpy(latent.astype(np.float32))[None])
        return out[0].numpy().astype(float)

    @torch.no_grad()
    def normalise(self, proprio: np.ndarray) -> np.ndarray:
        return self.model.proprio_norm(torch.from_numpy(proprio.astype(np.float32))).numpy()


def load_decoder(model_path: str | Path) -> FrozenDecoder:
    model, _, _ = load_model(model_path)
    return FrozenDecoder(model)


class HumanoidTaskEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, config: ReuseEnvConfig, starts: list[StartState], decoder: FrozenDecoder,
                 body: Humanoid | None = None):
        """``decoder`` is needed in both action spaces: its statistics normalise the
        observation, so the two baselines see the same inputs."""
        super().__init__()
        self.config, self.starts, self.decoder = config, starts, decoder
        self.body = body or load_humanoid()
        self.model = copy.deepcopy(self.body.model)
        self.data = mujoco.MjData(self.model)
        self.observer = Observer(self.body, (1,))
        self.task: Task = make_task(config.task, self.body.root_body_id)
        self.substeps = int(round(CONTROL_DT_S / PHYSICS_DT_S))
        self.max_steps = int(round(config.episode_s / CONTROL_DT_S))
        size = decoder.latent_size if config.action_space == "latent" else self.model.nu
        self.action_space = gym.spaces.Box(-1.0, 1.0, (size,), np.float32)
        obs_size = sum(self.observer.observe(self.data, (n,))[n].size for n in PROPRIOCEPTION) + self.task.observation_size
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_size,), np.float32)
        self.rng = np.random.default_rng(0)
        self.steps = 0
        self.latent = np.zeros(decoder.latent_size)
        self._proprio = np.zeros(0)

    def proprio(self) -> np.ndarray:
        features = self.observer.observe(self.data, PROPRIOCEPTION)
        return np.concatenate([features[n] for n in PROPRIOCEPTION])

    def observe(self) -> np.ndarray:
        self._proprio = self.proprio()
        return np.concatenate([self.decoder.normalise(self._proprio), self.task.observe(self.data)]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        start = self.starts[int(self.rng.integers(len(self.starts)))]
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:], self.data.qvel[:], self.data.act[:] = start.qpos, start.qvel, start.act
        # As the tracking environment: forward with actuation off, then each step begins with
        # mj_step2 (dm_control's legacy stepping).
        flags = int(self.model.opt.disableflags)
        self.model.opt.disableflags = flags | int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        mujoco.mj_forward(self.model, self.data)
        self.model.opt.disableflags = flags
        self._bad_qacc = int(self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        self.task.reset(self.rng, self.data)
        self.steps = 0
        return self.observe(), {"clip": start.clip}

    def controls(self, action: np.ndarray) -> np.ndarray:
        """Joint controls of the policy's action: through the frozen decoder, or as they are."""
        action = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        if self.config.action_space == "raw":
            return action
        self.latent = self.config.latent_scale * action
        return self.decoder.action(self._proprio, self.latent)

    def step(self, action: np.ndarray):
        self.data.ctrl[:] = np.clip(self.controls(action), -1.0, 1.0)
        mujoco.mj_step2(self.model, self.data)
        mujoco.mj_step(self.model, self.data, self.substeps - 1)
        mujoco.mj_step1(self.model, self.data)
        # The accelerometer, touch and torque features need the acceleration stage (dm_control's
        # lazy mj_forward after a step), as the decoder saw them in training.
        mujoco.mj_forwardSkip(self.model, self.data, mujoco.mjtStage.mjSTAGE_VEL, 0)
        self.steps += 1
        bad_qacc = int(self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        diverged, self._bad_qacc = bad_qacc != self._bad_qacc, bad_qacc
        reward = 0.0 if diverged else self.task.step(self.data, self.rng)
        fallen = diverged or float(self.data.qpos[2]) < self.config.fallen_height_m
        truncated = self.steps >= self.max_steps and not fallen
        if fallen or truncated:
            self.task.end()
        info = {"fallen": fallen, **(self.task.metrics() if fallen or truncated else {})}
        return self.observe(), reward, fallen, truncated, info
