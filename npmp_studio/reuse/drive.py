"""Drive the humanoid live with a trained high-level policy: the app's "drive" mode.

A :class:`Driver` owns one task environment and its policy; ``step()`` advances one control
step (0.03 s of physics) and returns what to draw. The user steers by moving the target
(``set_target_xy``, from a click on the floor) or the target speed (``set_target_speed``); a
fall restarts the episode. Thread-safe: the app's drive thread steps while GUI callbacks steer.

Usage::

    driver = Driver.load("models/hl_go_to_target.pt")
    frame = driver.step()                 # frame.qpos, frame.latent, frame.target_xy, ...
    driver.set_target_xy([2.0, 1.0])
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from npmp_studio.reuse.env import HumanoidTaskEnv
from npmp_studio.reuse.tasks import GoToTarget, TargetSpeed
from npmp_studio.reuse.train import HighLevelPolicy, ReuseTrainConfig, load_policy, make_env


@dataclass(frozen=True)
class DriveFrame:
    qpos: np.ndarray
    latent: np.ndarray | None
    """The latent the policy chose (None for a raw-action policy)."""
    reward: float
    restarted: bool
    """The walker fell on this step and the episode started again."""
    target_xy: np.ndarray | None
    target_speed_mps: float | None
    speed_mps: float | None


class Driver:
    def __init__(self, policy: HighLevelPolicy, config: ReuseTrainConfig, env: HumanoidTaskEnv | None = None,
                 seed: int = 0):
        self.policy, self.config = policy, config
        self.env = env or make_env(config)
        self._lock = threading.Lock()
        self._observation, _ = self.env.reset(seed=seed)
        self.falls = 0

    @classmethod
    def load(cls, path: str | Path, seed: int = 0) -> "Driver":
        policy, config, _ = load_policy(path)
        return cls(policy, config, seed=seed)

    @property
    def task_name(self) -> str:
        return self.config.env.task

    def set_target_xy(self, target_xy) -> None:
        """Move the go-to-target task's target (world floor coordinates)."""
        with self._lock:
            if not isinstance(self.env.task, GoToTarget):
                raise ValueError(f"this policy drives the {self.task_name} task, which has no target position")
            self.env.task.place_target(np.asarray(target_xy, dtype=float))
            self._observation = self.env.observe()

    def set_target_speed(self, speed_mps: float) -> None:
        with self._lock:
            if not isinstance(self.env.task, TargetSpeed):
                raise ValueError(f"this policy drives the {self.task_name} task, which has no target speed")
            self.env.task.set_target(speed_mps)
            self._observation = self.env.observe()

    def step(self) -> DriveFrame:
        with self._lock:
            env = self.env
            observation, reward, terminated, truncated, _ = env.step(self.policy.act(self._observation))
            task = env.task
            speed = task.forward_speed(env.data) if isinstance(task, TargetSpeed) else None
            target_xy = task.target.copy() if isinstance(task, GoToTarget) else None
            target_speed = task.target_mps if isinstance(task, TargetSpeed) else None
            # A user steering live keeps their target: an episode's time limit does not apply.
            restarted = bool(terminated)
            qpos = env.data.qpos.copy()
            latent = env.latent.copy() if env.config.action_space == "latent" else None
            if terminated:
                self.falls += 1
                observation, _ = env.reset()
                if target_xy is not None:
                    env.task.place_target(target_xy)
                    observation = env.observe()
            elif truncated:
                env.steps = 0
            self._observation = observation
            return DriveFrame(qpos, latent, float(reward), restarted, target_xy, target_speed, speed)
