"""Run the receding-horizon iLQR tracker on one clip of the references library, in physics.

The expert's nominal is what it executed: states ``s*_t``, controls ``a*_t``, and the first-step
feedback gain of each MPC solve ``K_t``. The environment is :class:`npmp_studio.sim.TrackingEnv`
(dm_control's reward and termination), with no force on the root.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np

from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.experts.ilqr import ILQRConfig, Tracker
from npmp_studio.humanoid import load_humanoid
from npmp_studio.references.dynamics import accelerations
from npmp_studio.references.feedforward import activations
from npmp_studio.sim import ReferenceFeatures, TrackingEnv


@dataclass
class ExpertRun:
    clip: str
    states: np.ndarray
    """(S + 1, nq + nv + na) executed states."""
    controls: np.ndarray
    """(S, nu) executed controls."""
    gains: np.ndarray
    """(S, nu, nx) first-step iLQR gains."""
    rewards: np.ndarray
    """(S,) dm_control comic rewards."""
    survived_steps: int
    clip_steps: int
    wall_s: float

    @property
    def normalized_length(self) -> float:
        return self.survived_steps / max(self.clip_steps, 1)


def run_expert(
    reference: ReferenceTrajectory,
    ctrl: np.ndarray,
    act0: np.ndarray,
    config: ILQRConfig = ILQRConfig(),
    *,
    max_steps: int | None = None,
    progress=None,
    first_step: int = 0,
    first_state: np.ndarray | None = None,
    first_plan: np.ndarray | None = None,
    past_end: str = "hold",
    nominal_jacobians: tuple[np.ndarray, np.ndarray] | None = None,
    jacobian_refresh_steps: int | None = None,
) -> ExpertRun:
    """MPC from the clip's first frame until the episode ends or tracking fails.

    ``first_step`` / ``first_state`` / ``first_plan`` start it later, from a given physics state
    (``qpos, qvel, act``) and warm-start plan (re-planning the tail of an existing nominal; the
    returned run then starts at ``first_step``). ``past_end`` says what the last planning windows
    aim at beyond the reference's last frame: ``"hold"`` that frame (the default: the plan keeps
    its length, and its last steps track a reference that stands still while the body moves on),
    ``"truncate"`` nothing (the window is cut at the last frame, so no step plans toward a
    target the clip does not have). ``nominal_jacobians`` (see :class:`Tracker`) replace the
    solves' finite differences by an expert nominal's; ``jacobian_refresh_steps`` reuses
    each solve's Jacobians in the next beyond its first steps (see :class:`Tracker`).
    """
    if past_end not in ("hold", "truncate"):
        raise ValueError(f"past_end must be 'hold' or 'truncate', got {past_end!r}")
    body = load_humanoid()
    qvel, _ = accelerations(body, reference.qpos, reference.dt_s)
    acts = activations(body, ctrl, act0)
    tracker = Tracker(body, reference.qpos, qvel, ctrl, acts, config, nominal_jacobians, jacobian_refresh_steps)
    env = TrackingEnv(ReferenceFeatures.from_trajectory(reference))
    env.reset(first_step)
    if first_state is None:
        env.data.act[:] = act0  # start the servos where the nominal has them
    else:
        nq, nv = body.nq, body.nv
        env.data.qpos[:], env.data.qvel[:], env.data.act[:] = first_state[:nq], first_state[nq : nq + nv], first_state[nq + nv :]
    mujoco.mj_forward(env.model, env.data)
    # The episode ends where the reference runs out of the 5 future frames the encoder sees
    # (dm_control's ``last_step``), a few frames before the clip's end.
    steps = env.last_step if max_steps is None else min(max_steps, env.last_step)
    last_frame = len(reference.qpos) - 1

    def window(t: int) -> int:
        return config.horizon if past_end == "hold" else max(1, min(config.horizon, last_frame - t))

    plan = np.array([ctrl[min(k, len(ctrl) - 1)] for k in range(first_step, first_step + window(first_step))])
    if first_plan is not None:
        plan[: len(first_plan)] = first_plan[: len(plan)]
    states, controls, gains, rewards = [], [], [], []
    start = time.perf_counter()
    survived = first_step
    for t in range(first_step, steps):
        state = np.concatenate([env.data.qpos, env.data.qvel, env.data.act])
        plan, gain, _ = tracker.optimise(state, plan, t)
        states.append(state)
        controls.append(plan[0].copy())
        gains.append(gain)
        result = env.step(plan[0])
        rewards.append(result.reward)
        if progress is not None:
            progress(t, result)
        if result.failed:
            break
        survived = t + 1
        if result.done:
            break
        length = window(t + 1)
        extra = [ctrl[min(t + 1 + k, len(ctrl) - 1)] for k in range(len(plan) - 1, length)]
        plan = np.vstack([plan[1:], *extra])[:length] if extra else plan[1 : 1 + length]
    states.append(np.concatenate([env.data.qpos, env.data.qvel, env.data.act]))
    return ExpertRun(
        clip=reference.name,
        states=np.array(states),
        controls=np.array(controls),
        gains=np.array(gains),
        rewards=np.array(rewards),
        survived_steps=survived,
        clip_steps=steps,
        wall_s=time.perf_counter() - start,
    )


def raw_feedforward(reference: ReferenceTrajectory):
    """Feed-forward of a reference that has not been through the references stage (for
    comparisons): its own contact labels and inverse dynamics."""
    from npmp_studio.references.contacts import label_contacts, track_parts
    from npmp_studio.references.dynamics import inverse_dynamics
    from npmp_studio.references.feedforward import feedforward

    body = load_humanoid()
    labels = label_contacts(track_parts(body, reference.qpos, reference.dt_s), reference.dt_s)
    nominal = feedforward(body, reference.qpos, inverse_dynamics(body, reference.qpos, reference.dt_s, labels).joint_torque_nm)
    return nominal.ctrl, nominal.act0

