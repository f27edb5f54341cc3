"""``TrackingEnv``: the position-controlled CMU humanoid tracking one reference clip.

Plain MuJoCo stepping of the same model dm_control's ``MultiClipMocapTracking`` task builds
(2020 walker, flat floor, physics step 0.005 s, control step = the clip's 0.03 s, so 6
substeps). The reward is dm_control's ``comic`` reward and the episode fails when the
termination error exceeds 0.3; both agree with dm_control's task on the same clip and actions
(``tests/test_sim.py``). Nothing ever pushes the root: ``qfrc_applied`` and ``xfrc_applied``
stay zero, the only forces are the 56 joint actuators, gravity and contacts.

Usage::

    reference = ReferenceFeatures.from_library("assets/library.h5", "cmu_002_03")
    env = TrackingEnv(reference)
    env.reset(start_step=0)
    while True:
        result = env.step(env.hold_action())     # (56,) in [-1, 1], actuator order
        obs = env.observation()                  # dict of flat arrays (computed on demand)
        if result.done:
            break

Stepping follows dm_control's legacy scheme (``Physics.step`` with ``legacy_step=True``):
``mj_step2``, then ``mj_step`` for the remaining substeps, then ``mj_step1``, so every
position- and velocity-dependent field is current after a step at the cost of exactly 6
physics steps per control step. dm_control's task then reads a field that makes its
``mjcf.Physics`` run ``mj_forward`` (it is "dirty" since ``ctrl`` was written), so the
acceleration-stage sensors it observes (accelerometer, touch, torque) belong to the final
state; :meth:`TrackingEnv.observation` does the same with ``mj_forwardSkip`` from the
velocity stage, only when such a sensor is observed. Neither changes the state.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Literal

import mujoco
import numpy as np

from npmp_studio.humanoid import Humanoid, load_humanoid
from npmp_studio.sim.observations import (
    MOCAPACT_REFERENCE,
    PROPRIOCEPTION,
    Observer,
    contiguous_index,
    feature_size,
)
from npmp_studio.sim.reference import ReferenceFeatures
from npmp_studio.sim.reward import RewardConfig, RewardTerms, comic_reward, termination_error

_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION
_ACCELERATION_FEATURES = frozenset(
    {"walker/sensors_accelerometer", "walker/sensors_touch", "walker/sensors_torque"}
)
"""Features read from acceleration-stage sensors."""
_INIT_ERROR_LIMIT = 1e-2
"""dm_control refuses a start whose termination error exceeds this (a proto/walker mismatch)."""


@dataclass(frozen=True)
class TrackingConfig:
    """How an episode is run and observed. Defaults are dm_control's tracking task's (and
    MoCapAct's choice of observations)."""

    ref_steps: tuple[int, ...] = (1, 2, 3, 4, 5)
    """Future reference frames the reference features show (K = 5)."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    initial_activation: Literal["zero", "hold_reference"] = "zero"
    """Actuator activations at reset: ``"zero"`` as dm_control (``mj_resetData``; a
    position target at mid-range of each joint until the filter catches up), or
    ``"hold_reference"``: the controls that hold the start frame's joint angles."""
    proprioception: tuple[str, ...] = PROPRIOCEPTION
    reference_observables: tuple[str, ...] = MOCAPACT_REFERENCE

    @property
    def observables(self) -> tuple[str, ...]:
        return self.proprioception + self.reference_observables


@dataclass(frozen=True)
class StepResult:
    """What one control step produced (the observation is :meth:`TrackingEnv.observation`)."""

    reward: float
    terms: RewardTerms
    failed: bool
    """The termination error exceeded the threshold (or the physics diverged)."""
    clip_ended: bool
    """The last reference frame with ``max(ref_steps)`` frames ahead has been reached."""

    @property
    def termination_error(self) -> float:
        return self.terms.termination_error

    @property
    def done(self) -> bool:
        return self.failed or self.clip_ended

    @property
    def discount(self) -> float:
        """dm_control's: 0 when the episode failed, else 1."""
        return 0.0 if self.failed else 1.0


@dataclass(frozen=True)
class SimState:
    """A snapshot to return to: the clip step and MuJoCo's integration state."""

    time_step: int
    physics: np.ndarray
    """``mj_getState(..., mjSTATE_INTEGRATION)``: time, qpos, qvel, act, warm start, ctrl, ..."""


class TrackingEnv:
    """One humanoid tracking one reference; see the module docstring for an example.

    Args:
      reference: the clip to track (:class:`ReferenceFeatures`); :meth:`set_reference` swaps it.
      config: :class:`TrackingConfig`.
      body: the humanoid (default :func:`load_humanoid`).
    """

    def __init__(
        self,
        reference: ReferenceFeatures,
        config: TrackingConfig = TrackingConfig(),
        *,
        body: Humanoid | None = None,
    ):
        self.body = body or load_humanoid()
        self.config = config
        # A private copy: reset toggles the model's actuation flag, which must not race with
        # another environment stepping the shared model.
        self.model = copy.deepcopy(self.body.model)
        self.data = mujoco.MjData(self.model)
        self.observer = Observer(self.body, config.ref_steps)
        self.observer.check(config.observables)
        self._max_ref_step = int(max(config.ref_steps))
        self._root = self.body.root_body_id
        self._com_body = int(self.model.body_parentid[self._root])
        self._tracked = contiguous_index(self.body.tracking_body_ids)
        self._appendages = contiguous_index(self.body.appendage_ids)
        self._joint_qpos = contiguous_index(self.body.joint_qpos_adr)
        self._joint_qvel = contiguous_index(self.body.joint_dof_adr)
        self._ctrl = np.zeros(self.model.nu)
        self._state_size = mujoco.mj_stateSize(self.model, _STATE_SPEC)
        self._time_step = 0
        self._observation: dict[str, np.ndarray] | None = None
        self._substeps = 0
        self._needs_acceleration = bool(_ACCELERATION_FEATURES & set(config.observables))
        self._acceleration_current = True
        self.set_reference(reference)

    # Episode -----------------------------------------------------------------------------------

    def set_reference(self, reference: ReferenceFeatures) -> None:
        """Track another clip from the next :meth:`reset` (same model and data)."""
        substeps = reference.dt_s / self.model.opt.timestep
        if abs(substeps - round(substeps)) > 1e-6 or round(substeps) < 1:
            raise ValueError(
                f"clip {reference.name}: control step {reference.dt_s} s is not a multiple of the "
                f"physics step {self.model.opt.timestep} s"
            )
        if reference.num_frames < self._max_ref_step + 2:
            raise ValueError(
                f"clip {reference.name}: {reference.num_frames} frames, need at least "
                f"{self._max_ref_step + 2} to look {self._max_ref_step} frames ahead"
            )
        self.reference = reference
        self._substeps = int(round(substeps))

    @property
    def last_step(self) -> int:
        """The clip step at which an episode ends (dm_control's ``_last_step``)."""
        return self.reference.num_frames - self._max_ref_step - 1

    @property
    def time_step(self) -> int:
        """The reference frame the walker is at now."""
        return self._time_step

    @property
    def num_substeps(self) -> int:
        return self._substeps

    @property
    def control_dt_s(self) -> float:
        return self.reference.dt_s

    def observation_sizes(self) -> dict[str, int]:
        """Length of each configured feature."""
        return {n: feature_size(n, len(self.config.ref_steps)) for n in self.config.observables}

    def reset(self, start_step: int = 0) -> None:
        """Put the walker on the reference at ``start_step`` (its qpos and qvel), at rest
        actuators per ``config.initial_activation``, ``time`` 0, no forces applied."""
        if not 0 <= start_step < self.last_step:
            raise ValueError(
                f"clip {self.reference.name}: start step {start_step} outside [0, {self.last_step})"
            )
        model, data = self.model, self.data
        mujoco.mj_resetData(model, data)
        data.qpos[:] = self.reference.qpos(start_step)
        data.qvel[:] = self.reference.qvel(start_step)
        if self.config.initial_activation == "hold_reference":
            data.act[:] = self.hold_action(self.reference.joints[start_step])
        elif self.config.initial_activation != "zero":
            raise ValueError(
                f"initial_activation must be 'zero' or 'hold_reference', got {self.config.initial_activation!r}"
            )
        self._forward_without_actuation()
        self._acceleration_current = True
        self._bad_qacc = int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        self._time_step = start_step
        self._observation = None
        error = self._termination_error()
        if error > _INIT_ERROR_LIMIT:
            raise ValueError(
                f"clip {self.reference.name}: termination error {error:.3g} at its own start frame "
                f"(expected < {_INIT_ERROR_LIMIT}); the reference does not match this humanoid"
            )

    def _forward_without_actuation(self) -> None:
        """``mj_forward`` with actuation disabled, as dm_control's ``Physics.after_reset``: the
        state is complete for the next ``mj_step2`` and no control has acted yet."""
        flags = int(self.model.opt.disableflags)
        self.model.opt.disableflags = flags | int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        try:
            mujoco.mj_forward(self.model, self.data)
        finally:
            self.model.opt.disableflags = flags

    def step(self, action: np.ndarray) -> StepResult:
        """Apply ``action`` ((56,), actuator order, clipped to [-1, 1]) for one control step."""
        action = np.asarray(action, dtype=float)
        if action.shape != self._ctrl.shape:
            raise ValueError(f"action has shape {action.shape}, expected {self._ctrl.shape}")
        if self._time_step >= self.last_step:
            raise RuntimeError(f"clip {self.reference.name}: episode ended at step {self.last_step}; call reset()")
        model, data = self.model, self.data
        # np.minimum/maximum: the clip of np.clip at a fraction of its call overhead.
        np.minimum(np.maximum(action, -1.0, out=self._ctrl), 1.0, out=data.ctrl)
        mujoco.mj_step2(model, data)
        if self._substeps > 1:
            mujoco.mj_step(model, data, self._substeps - 1)
        mujoco.mj_step1(model, data)
        self._time_step += 1
        self._observation = None
        self._acceleration_current = False
        # MuJoCo resets the data and counts a warning when the accelerations blow up.
        bad_qacc = int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        diverged = bad_qacc != self._bad_qacc
        self._bad_qacc = bad_qacc
        terms = self.reward_terms()
        failed = diverged or terms.termination_error > self.config.reward.termination_error_threshold
        return StepResult(
            reward=0.0 if diverged else terms.reward,
            terms=terms,
            failed=failed,
            clip_ended=self._time_step == self.last_step,
        )

    # Reward ------------------------------------------------------------------------------------

    def _termination_error(self) -> float:
        t, data = self._time_step, self.data
        return termination_error(
            data.qpos[self._joint_qpos],
            data.xpos[self._tracked],
            self.reference.joints[t],
            self.reference.body_positions[t],
            self.config.reward.body_error_multiplier,
        )

    def reward_terms(self) -> RewardTerms:
        """The ``comic`` reward of the current state against the current reference frame."""
        data = self.data
        root_pos = data.xpos[self._root]
        root_mat = data.xmat[self._root].reshape(3, 3)
        return comic_reward(
            self.reference,
            self._time_step,
            center_of_mass=data.subtree_com[self._com_body],
            joints_velocity=data.qvel[self._joint_qvel],
            appendages=(data.xpos[self._appendages] - root_pos) @ root_mat,
            body_quaternions=data.xquat[self._tracked],
            error=self._termination_error(),
            config=self.config.reward,
        )

    # Observation -------------------------------------------------------------------------------

    def observation(self) -> dict[str, np.ndarray]:
        """Every configured feature (``config.observables``) as a flat array, computed once per step."""
        if self._observation is None:
            if self._needs_acceleration and not self._acceleration_current:
                # dm_control's lazy mj_forward after a step, from the velocity stage on.
                mujoco.mj_forwardSkip(self.model, self.data, mujoco.mjtStage.mjSTAGE_VEL, 0)
                self._acceleration_current = True
            self._observation = self.observer.observe(
                self.data, self.config.observables, self.reference, self._time_step
            )
        return self._observation

    def flat_observation(self) -> np.ndarray:
        """The configured features concatenated in ``config.observables`` order."""
        return np.concatenate(list(self.observation().values()))

    # Controls and state ------------------------------------------------------------------------

    def hold_action(self, joints: np.ndarray | None = None) -> np.ndarray:
        """(56,) controls whose position targets are ``joints`` ((56,), mocap order; default the
        reference at the next step), clipped to [-1, 1]."""
        if joints is None:
            joints = self.reference.joints[min(self._time_step + 1, self.reference.num_frames - 1)]
        target = np.asarray(joints, dtype=float)[self.body.actuator_joint_index]
        # Affine position actuator: force = g0 * u + b0 + b1 * q, zero at q = target.
        gain = self.model.actuator_gainprm[:, 0]
        bias0 = self.model.actuator_biasprm[:, 0]
        bias1 = self.model.actuator_biasprm[:, 1]
        return np.clip((-bias1 * target - bias0) / gain, -1.0, 1.0)

    def place(self, qpos: np.ndarray, qvel: np.ndarray, act: np.ndarray, time_step: int, last_control: np.ndarray) -> None:
        """Put the walker in a given state at clip step ``time_step`` as if it had just been
        stepped there with ``last_control`` (the controls feed the actuator-force, touch and
        torque features): the expert datasets observe perturbed and nominal states this way."""
        if not 0 <= time_step < self.last_step:
            raise ValueError(f"clip {self.reference.name}: time step {time_step} outside [0, {self.last_step})")
        self.data.qpos[:], self.data.qvel[:], self.data.act[:] = qpos, qvel, act
        np.minimum(np.maximum(last_control, -1.0), 1.0, out=self.data.ctrl)
        mujoco.mj_step1(self.model, self.data)
        self._bad_qacc = int(self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        self._time_step = time_step
        self._observation = None
        self._acceleration_current = False

    def get_state(self) -> SimState:
        state = np.empty(self._state_size)
        mujoco.mj_getState(self.model, self.data, state, _STATE_SPEC)
        return SimState(time_step=self._time_step, physics=state)

    def set_state(self, state: SimState) -> None:
        """Return to a :meth:`get_state` snapshot; stepping on from it repeats the same steps.

        Acceleration-stage sensors are recomputed for the restored state (with actuation
        disabled), so they can differ from the ones observed when the snapshot was taken.
        """
        if state.physics.shape != (self._state_size,):
            raise ValueError(f"state has shape {state.physics.shape}, expected ({self._state_size},)")
        mujoco.mj_setState(self.model, self.data, state.physics, _STATE_SPEC)
        self._forward_without_actuation()
        self._acceleration_current = True
        self._bad_qacc = int(self.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
        self._time_step = state.time_step
        self._observation = None
