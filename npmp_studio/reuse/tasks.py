"""The sparse-reward tasks of the paper's reuse experiment (Sec. 3.3, Fig. 6), on the walker's
state alone: what the high-level policy observes of the task, and its reward.

- Go-to-target: a target on the floor 1-3 m away; reward 1 on each step the root is within
  ``near_m`` of it (sparse); after ``dwell_steps`` such steps it is *reached* and jumps to a new
  place; one that is not reached in ``target_time_limit_s`` is *missed* and jumps too.
- Target speed: a forward-speed target that changes every 2-4 s; reward
  ``exp(-(v - v*)^2 / (2 sigma^2))``, v the root's horizontal velocity along its heading.

A task is stateful per episode: ``reset(rng, data)``, then ``observe(data)`` and
``step(data, rng)`` after each control step. Positions are the root's (``qpos[:3]``).

Usage::

    task = GoToTarget(GoToTargetConfig())
    task.reset(rng, data)
    reward = task.step(data, rng)      # after physics stepped
    features = task.observe(data)      # (4,) egocentric target vector, distance, time left
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from npmp_studio.humanoid import CONTROL_DT_S


def heading(data: mujoco.MjData, root_body: int) -> np.ndarray:
    """(2,) unit vector of the root's forward (x) axis projected on the floor."""
    forward = data.xmat[root_body].reshape(3, 3)[:2, 0]
    norm = np.linalg.norm(forward)
    return forward / norm if norm > 1e-9 else np.array([1.0, 0.0])


def to_egocentric(vector_xy: np.ndarray, forward_xy: np.ndarray) -> np.ndarray:
    """A floor vector in the frame of the walker's heading (x forward, y left)."""
    left = np.array([-forward_xy[1], forward_xy[0]])
    return np.array([vector_xy @ forward_xy, vector_xy @ left])


@dataclass(frozen=True)
class GoToTargetConfig:
    target_min_m: float = 1.0
    target_max_m: float = 3.0
    """A new target appears this far from the walker, in any direction."""
    near_m: float = 0.5
    dwell_steps: int = 5
    """Steps within ``near_m`` that count as reaching the target (0.15 s)."""
    target_time_limit_s: float = 8.0


@dataclass
class GoToTarget:
    config: GoToTargetConfig = field(default_factory=GoToTargetConfig)
    root_body: int = 1
    target: np.ndarray = field(default_factory=lambda: np.zeros(2))
    reached: int = 0
    missed: int = 0
    _near_steps: int = 0
    _target_steps: int = 0

    observation_size = 4
    name = "go_to_target"

    def reset(self, rng: np.random.Generator, data: mujoco.MjData) -> None:
        self.reached, self.missed = 0, 0
        self._new_target(rng, data)

    def place_target(self, target_xy: np.ndarray) -> None:
        """Set the target by hand (the app's click on the floor)."""
        self.target = np.asarray(target_xy, dtype=float)[:2].copy()
        self._near_steps, self._target_steps = 0, 0

    def _new_target(self, rng: np.random.Generator, data: mujoco.MjData) -> None:
        angle = rng.uniform(-np.pi, np.pi)
        distance = rng.uniform(self.config.target_min_m, self.config.target_max_m)
        self.place_target(data.qpos[:2] + distance * np.array([np.cos(angle), np.sin(angle)]))

    def observe(self, data: mujoco.MjData) -> np.ndarray:
        offset = to_egocentric(self.target - data.qpos[:2], heading(data, self.root_body))
        time_left = 1.0 - self._target_steps * CONTROL_DT_S / self.config.target_time_limit_s
        return np.array([*offset, np.linalg.norm(offset), time_left])

    def step(self, data: mujoco.MjData, rng: np.random.Generator) -> float:
        self._target_steps += 1
        near = float(np.linalg.norm(self.target - data.qpos[:2])) < self.config.near_m
        self._near_steps = self._near_steps + 1 if near else 0
        if self._near_steps >= self.config.dwell_steps:
            self.reached += 1
            self._new_target(rng, data)
        elif self._target_steps * CONTROL_DT_S >= self.config.target_time_limit_s:
            self.missed += 1
            self._new_target(rng, data)
        return 1.0 if near else 0.0

    def end(self) -> None:
        """The episode ended (a fall or the time limit): a target still open counts as missed
        only if its time had run out by more than half; otherwise it is not counted."""
        if self._target_steps * CONTROL_DT_S > 0.5 * self.config.target_time_limit_s:
            self.missed += 1

    def metrics(self) -> dict[str, float]:
        attempted = self.reached + self.missed
        return {"reached": self.reached, "missed": self.missed,
                "success_rate": self.reached / attempted if attempted else float("nan")}


@dataclass(frozen=True)
class SpeedConfig:
    speed_min_mps: float = 0.5
    speed_max_mps: float = 3.0
    """The clips the shipped NPMP saw walk at 1-1.5 m/s and run at 3-4 m/s."""
    change_min_s: float = 2.0
    change_max_s: float = 4.0
    sigma_mps: float = 0.3


@dataclass
class TargetSpeed:
    config: SpeedConfig = field(default_factory=SpeedConfig)
    root_body: int = 1
    target_mps: float = 1.0
    errors: list[float] = field(default_factory=list)
    _steps_left: int = 0
    _last_xy: np.ndarray = field(default_factory=lambda: np.zeros(2))

    observation_size = 2
    name = "speed"

    def reset(self, rng: np.random.Generator, data: mujoco.MjData) -> None:
        self.errors = []
        self._last_xy = data.qpos[:2].copy()
        self._new_target(rng)

    def set_target(self, speed_mps: float) -> None:
        """Set the target speed by hand (the app's slider); it then holds until the next change."""
        self.target_mps = float(speed_mps)

    def _new_target(self, rng: np.random.Generator) -> None:
        self.target_mps = float(rng.uniform(self.config.speed_min_mps, self.config.speed_max_mps))
        self._steps_left = int(rng.uniform(self.config.change_min_s, self.config.change_max_s) / CONTROL_DT_S)

    def forward_speed(self, data: mujoco.MjData) -> float:
        """Root displacement over the last control step along the heading, per second (the
        step's mean, not the instantaneous velocity, which swings within a stride)."""
        return float((data.qpos[:2] - self._last_xy) @ heading(data, self.root_body)) / CONTROL_DT_S

    def observe(self, data: mujoco.MjData) -> np.ndarray:
        return np.array([self.target_mps, self._steps_left * CONTROL_DT_S])

    def step(self, data: mujoco.MjData, rng: np.random.Generator) -> float:
        speed = self.forward_speed(data)
        self._last_xy = data.qpos[:2].copy()
        error = speed - self.target_mps
        self.errors.append(abs(error))
        reward = float(np.exp(-0.5 * (error / self.config.sigma_mps) ** 2))
        self._steps_left -= 1
        if self._steps_left <= 0:
            self._new_target(rng)
        return reward

    def end(self) -> None:
        pass

    def metrics(self) -> dict[str, float]:
        return {"mean_abs_speed_error_mps": float(np.mean(self.errors)) if self.errors else float("nan")}


Task = GoToTarget | TargetSpeed
TASKS = {"go_to_target": GoToTarget, "speed": TargetSpeed}


def make_task(name: str, root_body: int) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known: {sorted(TASKS)}")
    return TASKS[name](root_body=root_body)
