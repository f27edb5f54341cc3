"""One owner of the humanoid model: names, joint order, actuator ranges and time steps.

The model is compiled once through dm_control (so it is exactly the body its mocap tracking
tasks use) and then handed out as plain ``mujoco.MjModel`` for fast stepping.

Usage::

    body = load_humanoid()
    data = body.new_data()
    data.qpos[:] = body.standing_qpos()
    mujoco.mj_forward(body.model, data)
    feet = data.xpos[body.body_ids(["lfoot", "rfoot"])]
"""

from __future__ import annotations

import copy
import functools
import os
from dataclasses import dataclass, field

# MuJoCo-heavy code is ~3x slower with multithreaded BLAS on 2 cores (compute notes).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# dm_control imports glfw for its viewer; on a headless machine that only warns.
os.environ.setdefault("MUJOCO_GL", "disable")

import mujoco
import numpy as np

PHYSICS_DT_S = 0.005
"""Physics step of dm_control's tracking tasks (``DEFAULT_PHYSICS_TIMESTEP``)."""
CONTROL_DT_S = 0.03
"""Control step: the clip step of dm_control's CMU 2020 library (6 physics steps)."""

WALKER_PREFIX = "walker/"
ROOT_BODY = "root"
END_EFFECTOR_BODIES = ("rradius", "lradius", "rfoot", "lfoot")
"""dm_control's ``CMUHumanoid.end_effectors``, in its order."""
APPENDAGE_BODIES = END_EFFECTOR_BODIES + ("head",)
"""dm_control's ``appendages_pos``: the end effectors with the head appended."""


@dataclass(frozen=True, eq=False)  # identity hash: one instance per process
class Humanoid:
    """The compiled model plus every index other stages need.

    Joint vectors use dm_control's CMU mocap joint order (``joint_names``, 56 hinges), which is
    the order of the ``joints`` field in its HDF5 library; ``qpos`` is
    ``[root xyz (3), root quat wxyz (4), joints (56)]`` in that order too, because the walker's
    joints are declared in mocap order.
    """

    model: mujoco.MjModel
    joint_names: tuple[str, ...]
    """(56,) hinge names without the ``walker/`` prefix, in CMU mocap order."""
    joint_qpos_adr: np.ndarray
    """(56,) qpos addresses of ``joint_names``."""
    joint_dof_adr: np.ndarray
    """(56,) qvel addresses of ``joint_names``."""
    joint_range_rad: np.ndarray
    """(56, 2) lower and upper joint limits."""
    tracking_body_names: tuple[str, ...]
    """dm_control's ``mocap_tracking_bodies``: every walker body except the root."""
    tracking_body_ids: np.ndarray
    root_body_id: int
    end_effector_ids: np.ndarray
    appendage_ids: np.ndarray
    actuator_names: tuple[str, ...]
    """(56,) actuator names in model (alphabetical) order, without prefix."""
    actuator_joint_index: np.ndarray
    """(56,) index into ``joint_names`` of the joint each actuator drives."""
    standing_root_pos: tuple[float, float, float] = (0.0, 0.0, 1.143)
    standing_root_quat: tuple[float, float, float, float] = field(
        default=(0.859, 1.0, 1.0, 0.859)
    )
    """dm_control's upright pose for the V2020 walker (unnormalised quaternion as it gives it)."""

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def nv(self) -> int:
        return int(self.model.nv)

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def mass_kg(self) -> float:
        return float(self.model.body_subtreemass[self.root_body_id])

    def new_data(self) -> mujoco.MjData:
        return mujoco.MjData(self.model)

    def body_id(self, name: str) -> int:
        """Id of a walker body given without prefix, e.g. ``"lfoot"``."""
        body_id = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, WALKER_PREFIX + name)
        if body_id < 0:
            raise KeyError(f"the humanoid has no body {name!r}")
        return body_id

    def body_ids(self, names: list[str] | tuple[str, ...]) -> np.ndarray:
        return np.array([self.body_id(n) for n in names], dtype=int)

    def joint_index(self, name: str) -> int:
        """Index of a hinge (without prefix) in ``joint_names``."""
        try:
            return self.joint_names.index(name)
        except ValueError:
            raise KeyError(f"the humanoid has no joint {name!r}") from None

    def standing_qpos(self) -> np.ndarray:
        """(nq,) dm_control's upright pose with all joints at zero."""
        qpos = np.zeros(self.nq)
        qpos[:3] = self.standing_root_pos
        quat = np.asarray(self.standing_root_quat, dtype=float)
        qpos[3:7] = quat / np.linalg.norm(quat)
        return qpos


def _strip(name: str) -> str:
    return name[len(WALKER_PREFIX):] if name.startswith(WALKER_PREFIX) else name


def build_dm_control_physics():
    """The walker, its arena and a dm_control ``mjcf.Physics`` with the tracking time step.

    Exposed for tests and for checks against dm_control's own code; other code should use
    :func:`load_humanoid`.
    """
    from dm_control import mjcf
    from dm_control.locomotion.arenas import floors
    from dm_control.locomotion.walkers import cmu_humanoid

    walker = cmu_humanoid.CMUHumanoidPositionControlledV2020()
    arena = floors.Floor()
    arena.add_free_entity(walker)
    arena.mjcf_model.option.timestep = PHYSICS_DT_S
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    return walker, arena, physics


@functools.lru_cache(maxsize=1)
def load_humanoid() -> Humanoid:
    """Compile the humanoid once per process and index it."""
    walker, _, physics = build_dm_control_physics()
    # A standalone copy: the plain-mujoco model must not share state with dm_control's physics.
    model = copy.deepcopy(physics.model.ptr)
    joint_names = tuple(j.name for j in walker.mocap_joints)
    joint_ids = [
        mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, WALKER_PREFIX + n) for n in joint_names
    ]
    tracking_names = tuple(b.name for b in walker.mocap_tracking_bodies)
    actuator_names = tuple(_strip(model.actuator(i).name) for i in range(model.nu))
    actuator_joint_index = np.array(
        [joint_ids.index(int(model.actuator_trnid[i, 0])) for i in range(model.nu)]
    )

    def ids(names):
        return np.array(
            [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, WALKER_PREFIX + n) for n in names]
        )

    return Humanoid(
        model=model,
        joint_names=joint_names,
        joint_qpos_adr=np.array([model.jnt_qposadr[j] for j in joint_ids]),
        joint_dof_adr=np.array([model.jnt_dofadr[j] for j in joint_ids]),
        joint_range_rad=np.array([model.jnt_range[j] for j in joint_ids]),
        tracking_body_names=tracking_names,
        tracking_body_ids=ids(tracking_names),
        root_body_id=int(ids([ROOT_BODY])[0]),
        end_effector_ids=ids(END_EFFECTOR_BODIES),
        appendage_ids=ids(APPENDAGE_BODIES),
        actuator_names=actuator_names,
        actuator_joint_index=actuator_joint_index,
    )
