"""What the policy sees: proprioception and the egocentric reference, computed from ``mjData``.

Every feature is the one dm_control's tracking task returns under the same name (its walker
observables in ``cmu_humanoid.py`` / ``legacy_base.py`` and its task's reference observables in
``reference_pose/tracking.py``), corruptors included; ``tests/test_sim.py`` checks each against
dm_control's own observation on the same states. Names keep dm_control's ``walker/`` prefix so
that data sets and policies use MoCapAct's keys.

Proprioception (s_t), all read after the control step, like dm_control's observation:

==============================  ====  =============================  ==============================
feature                         size  frame                          source
==============================  ====  =============================  ==============================
walker/joints_pos               56    joint angles, actuator order   ``qpos`` of actuated hinges
walker/joints_vel               56    actuator order                 ``qvel`` of actuated hinges
walker/actuator_activation      56    actuator order                 ``act`` (filter state, [-1, 1])
walker/body_height              1     world z of the root            ``xpos[root, 2]``
walker/end_effectors_pos        12    root frame, minus root         ``framepos`` sensors: rradius,
                                                                     lradius, rfoot, lfoot
walker/appendages_pos           15    root frame, minus root         ``xpos``, ``xmat``: end
                                                                     effectors then head
walker/world_zaxis              3     root frame                     ``xmat[root][6:9]``
walker/sensors_gyro             3     root site frame (rad/s)        ``gyro`` sensor
walker/sensors_velocimeter      3     root site frame (m/s)          ``velocimeter`` sensor
walker/sensors_accelerometer    3     root site frame (m/s^2)        ``accelerometer`` sensor
walker/sensors_touch            10    binary                         ``touch`` sensors > 1e-3 N
walker/sensors_torque           6     humerus sites, squashed        ``tanh(2 tau / 60)`` of the
                                                                     two ``torque`` sensors
==============================  ====  =============================  ==============================

Total 224. "Actuator order" is the model's (alphabetical) actuator order, dm_control's
``observable_joints``; the action uses the same order. Acceleration-stage sensors
(accelerometer, touch, torque) hold the values of the last physics substep's acceleration
stage, as in dm_control's legacy stepping; after a reset they are computed with actuation
disabled, as dm_control's ``Physics.after_reset`` does.

Reference features (the encoder's input): for each of the ``K`` future steps ``t + k``,
``k`` in ``ref_steps`` (default 1..5), relative to the walker's current state:

=======================================  =========  ===================================================
feature                                  size (K=5) definition
=======================================  =========  ===================================================
walker/reference_rel_bodies_pos_local    K*31*3=465 ``(ref_body_pos[t+k] - body_pos) @ R_root``
walker/reference_rel_bodies_quats        K*31*4=620 ``conj(body_quat) * ref_body_quat[t+k]`` per body
walker/reference_rel_joints              K*56=280   ``ref_joints[t+k] - joints``, actuator order
walker/reference_rel_root_pos_local      K*3=15     ``(ref_root_pos[t+k] - root_pos) @ R_root``
walker/reference_rel_root_quat           K*4=20     ``conj(root_quat) * ref_root_quat[t+k]``
walker/reference_ego_bodies_quats        K*31*4=620 ``conj(ref_root_quat[t+k]) * ref_body_quat[t+k]``
walker/reference_appendages_pos          K*5*3=75   the reference's own appendages (its root frame)
walker/reference_rel_bodies_pos_global   K*31*3=465 ``ref_body_pos[t+k] - body_pos`` (world frame)
=======================================  =========  ===================================================

The 31 bodies are ``Humanoid.tracking_body_names`` (every walker body but the root); ``R_root``
is the root's ``xmat``; ``root_quat`` is the free joint's ``qpos[3:7]``; quaternions are wxyz.
MoCapAct's policies see the first two (``MOCAPACT_REFERENCE``), the default here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import mujoco
import numpy as np

from npmp_studio.humanoid import Humanoid
from npmp_studio.sim.reference import ReferenceFeatures

TOUCH_THRESHOLD_N = 1e-3
"""dm_control's ``_TOUCH_THRESHOLD``: a touch sensor reads 1 above this force."""
TORQUE_SCALE_NM = 60.0
"""dm_control's ``_TORQUE_THRESHOLD``: torque sensors are observed as ``tanh(2 tau / 60)``."""


@dataclass(frozen=True)
class FeatureSpec:
    """One row of the feature table: name, size per frame, frame, source."""

    name: str
    size: int
    frame: str
    source: str


PROPRIOCEPTION_TABLE: tuple[FeatureSpec, ...] = (
    FeatureSpec("walker/joints_pos", 56, "joint angles, actuator order", "qpos"),
    FeatureSpec("walker/joints_vel", 56, "actuator order", "qvel"),
    FeatureSpec("walker/actuator_activation", 56, "actuator order", "act"),
    FeatureSpec("walker/body_height", 1, "world z of root", "xpos"),
    FeatureSpec("walker/end_effectors_pos", 12, "root frame, relative to root", "framepos sensors"),
    FeatureSpec("walker/appendages_pos", 15, "root frame, relative to root", "xpos, xmat"),
    FeatureSpec("walker/world_zaxis", 3, "root frame", "xmat"),
    FeatureSpec("walker/sensors_gyro", 3, "root site frame", "gyro sensor"),
    FeatureSpec("walker/sensors_velocimeter", 3, "root site frame", "velocimeter sensor"),
    FeatureSpec("walker/sensors_accelerometer", 3, "root site frame", "accelerometer sensor"),
    FeatureSpec("walker/sensors_touch", 10, "binary", "touch sensors > 1e-3"),
    FeatureSpec("walker/sensors_torque", 6, "humerus sites, squashed", "tanh(2 tau / 60)"),
)
"""Proprioception features and their sizes (see the module docstring)."""

REFERENCE_TABLE: tuple[FeatureSpec, ...] = (
    FeatureSpec("walker/reference_rel_bodies_pos_local", 31 * 3, "root frame", "reference, body xpos"),
    FeatureSpec("walker/reference_rel_bodies_quats", 31 * 4, "per body", "reference, body xquat"),
    FeatureSpec("walker/reference_rel_joints", 56, "actuator order", "reference, qpos"),
    FeatureSpec("walker/reference_rel_root_pos_local", 3, "root frame", "reference, qpos"),
    FeatureSpec("walker/reference_rel_root_quat", 4, "root", "reference, qpos"),
    FeatureSpec("walker/reference_ego_bodies_quats", 31 * 4, "reference root", "reference only"),
    FeatureSpec("walker/reference_appendages_pos", 5 * 3, "reference root frame", "reference only"),
    FeatureSpec("walker/reference_rel_bodies_pos_global", 31 * 3, "world", "reference, body xpos"),
)
"""Reference features; ``size`` is per future step (multiply by ``len(ref_steps)``)."""

PROPRIOCEPTION: tuple[str, ...] = tuple(spec.name for spec in PROPRIOCEPTION_TABLE)
"""Every proprioception feature (MoCapAct's walker observables), the default set."""
MOCAPACT_REFERENCE: tuple[str, ...] = (
    "walker/reference_rel_bodies_pos_local",
    "walker/reference_rel_bodies_quats",
)
"""The reference features MoCapAct's experts and its NPMP see."""

_SIZES = {spec.name: spec.size for spec in PROPRIOCEPTION_TABLE + REFERENCE_TABLE}
_REFERENCE_NAMES = frozenset(spec.name for spec in REFERENCE_TABLE)

# Left-multiplication matrix of a quaternion: quat_mul(a, b) = (a[_QMAT_IDX] * _QMAT_SIGN) @ b.
_QMAT_IDX = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_QMAT_SIGN = np.array([[1.0, -1, -1, -1], [1, 1, -1, 1], [1, 1, 1, -1], [1, -1, 1, 1]])
_CONJ = np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of wxyz quaternions ``(..., 4)``, broadcast over leading axes."""
    return np.matmul(a[..., _QMAT_IDX] * _QMAT_SIGN, b[..., None])[..., 0]


_QMAT_SIGN_CONJ = _QMAT_SIGN * _CONJ[_QMAT_IDX]
"""``conj(a)[_QMAT_IDX] * _QMAT_SIGN == a[_QMAT_IDX] * _QMAT_SIGN_CONJ``."""


def quat_diff(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``conj(source) * target``: the rotation from ``source`` to ``target`` (dm_control's),
    broadcast over leading axes."""
    return np.matmul(source[..., _QMAT_IDX] * _QMAT_SIGN_CONJ, target[..., None])[..., 0]


def feature_size(name: str, num_ref_steps: int) -> int:
    """Length of feature ``name`` as observed (reference features span every future step)."""
    try:
        size = _SIZES[name]
    except KeyError:
        raise KeyError(f"unknown observation {name!r}; known: {sorted(_SIZES)}") from None
    return size * num_ref_steps if name in _REFERENCE_NAMES else size


def contiguous_index(ids: np.ndarray) -> slice | np.ndarray:
    """A slice when ``ids`` are consecutive (a view instead of a gather), else the ids."""
    ids = np.asarray(ids, dtype=int)
    if ids.size and np.all(np.diff(ids) == 1):
        return slice(int(ids[0]), int(ids[-1]) + 1)
    return ids


def _sensor_rows(model: mujoco.MjModel, sensor_type: mujoco.mjtSensor, names: tuple[str, ...] | None = None) -> np.ndarray:
    """``sensordata`` rows of the walker's sensors of one type (or of the named ones, in order)."""
    if names is not None:
        ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name) for name in names]
        if min(ids) < 0:
            raise KeyError(f"the humanoid lacks one of the sensors {names}")
    else:
        ids = [i for i in range(model.nsensor) if model.sensor_type[i] == sensor_type]
    rows = [np.arange(model.sensor_adr[i], model.sensor_adr[i] + model.sensor_dim[i]) for i in ids]
    return np.concatenate(rows)


class Observer:
    """Computes named features of one ``MjData`` for one humanoid; index work happens once.

    Usage::

        observer = Observer(load_humanoid(), ref_steps=(1, 2, 3, 4, 5))
        obs = observer.observe(data, ("walker/joints_pos",), reference, time_step)
    """

    def __init__(self, body: Humanoid, ref_steps: tuple[int, ...]):
        model = body.model
        self.body = body
        self.ref_steps = np.asarray(ref_steps, dtype=int)
        if self.ref_steps.size == 0 or np.any(np.diff(self.ref_steps) <= 0) or self.ref_steps[0] < 1:
            raise ValueError(f"ref_steps must be increasing and positive, got {tuple(ref_steps)}")
        # Frames time_step + ref_steps; a slice (a view, no gather) when they are consecutive.
        consecutive = bool(np.all(np.diff(self.ref_steps) == 1))
        first, last = int(self.ref_steps[0]), int(self.ref_steps[-1]) + 1
        self._window: Callable[[int], slice | np.ndarray] = (
            (lambda t: slice(t + first, t + last)) if consecutive else (lambda t: t + self.ref_steps)
        )
        self.root = body.root_body_id
        self.tracked = contiguous_index(body.tracking_body_ids)
        self.appendages = contiguous_index(body.appendage_ids)
        self.joint_qpos = contiguous_index(body.joint_qpos_adr)
        # Actuator (observable) order: qpos/qvel addresses of each actuator's joint.
        self.actuated_qpos = contiguous_index(body.joint_qpos_adr[body.actuator_joint_index])
        self.actuated_qvel = contiguous_index(body.joint_dof_adr[body.actuator_joint_index])
        self.mocap_to_actuator = body.actuator_joint_index
        self.gyro = contiguous_index(_sensor_rows(model, mujoco.mjtSensor.mjSENS_GYRO))
        self.velocimeter = contiguous_index(_sensor_rows(model, mujoco.mjtSensor.mjSENS_VELOCIMETER))
        self.accelerometer = contiguous_index(_sensor_rows(model, mujoco.mjtSensor.mjSENS_ACCELEROMETER))
        self.touch = contiguous_index(_sensor_rows(model, mujoco.mjtSensor.mjSENS_TOUCH))
        self.torque = contiguous_index(_sensor_rows(model, mujoco.mjtSensor.mjSENS_TORQUE))
        effector_names = tuple(
            model.body(int(i)).name.split("/", 1)[1] + "_end_effector" for i in body.end_effector_ids
        )
        self.end_effectors = contiguous_index(
            _sensor_rows(model, mujoco.mjtSensor.mjSENS_FRAMEPOS, tuple("walker/" + n for n in effector_names))
        )
        self._functions: dict[str, Callable[[mujoco.MjData, ReferenceFeatures | None, int], np.ndarray]] = {
            "walker/joints_pos": lambda d, r, t: d.qpos[self.actuated_qpos].copy(),
            "walker/joints_vel": lambda d, r, t: d.qvel[self.actuated_qvel].copy(),
            "walker/actuator_activation": lambda d, r, t: d.act.copy(),
            "walker/body_height": lambda d, r, t: d.xpos[self.root, 2:3].copy(),
            "walker/end_effectors_pos": lambda d, r, t: d.sensordata[self.end_effectors].copy(),
            "walker/appendages_pos": self._appendages_pos,
            "walker/world_zaxis": lambda d, r, t: d.xmat[self.root, 6:9].copy(),
            "walker/sensors_gyro": lambda d, r, t: d.sensordata[self.gyro].copy(),
            "walker/sensors_velocimeter": lambda d, r, t: d.sensordata[self.velocimeter].copy(),
            "walker/sensors_accelerometer": lambda d, r, t: d.sensordata[self.accelerometer].copy(),
            "walker/sensors_touch": lambda d, r, t: (d.sensordata[self.touch] > TOUCH_THRESHOLD_N).astype(float),
            "walker/sensors_torque": lambda d, r, t: np.tanh(d.sensordata[self.torque] * (2.0 / TORQUE_SCALE_NM)),
            "walker/reference_rel_bodies_pos_local": self._rel_bodies_pos_local,
            "walker/reference_rel_bodies_quats": self._rel_bodies_quats,
            "walker/reference_rel_joints": self._rel_joints,
            "walker/reference_rel_root_pos_local": self._rel_root_pos_local,
            "walker/reference_rel_root_quat": self._rel_root_quat,
            "walker/reference_ego_bodies_quats": self._ego_bodies_quats,
            "walker/reference_appendages_pos": lambda d, r, t: r.appendages[self._window(t)].reshape(-1),
            "walker/reference_rel_bodies_pos_global": self._rel_bodies_pos_global,
        }

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._functions)

    def check(self, names: tuple[str, ...]) -> None:
        unknown = [n for n in names if n not in self._functions]
        if unknown:
            raise KeyError(f"unknown observations {unknown}; known: {list(self._functions)}")

    def observe(
        self, data: mujoco.MjData, names: tuple[str, ...], reference: ReferenceFeatures | None = None, time_step: int = 0
    ) -> dict[str, np.ndarray]:
        """Each feature of ``names`` as a flat float64 array; reference features need
        ``reference`` and the current ``time_step`` (its frames ``time_step + ref_steps``)."""
        return {name: self._functions[name](data, reference, time_step) for name in names}

    # Walker features ---------------------------------------------------------------------------

    def _root_frame(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        return data.xpos[self.root], data.xmat[self.root].reshape(3, 3)

    def _appendages_pos(self, data, reference, time_step):
        root_pos, root_mat = self._root_frame(data)
        return ((data.xpos[self.appendages] - root_pos) @ root_mat).reshape(-1)

    # Reference features ------------------------------------------------------------------------

    def _rel_bodies_pos_global(self, data, reference, time_step):
        return (reference.body_positions[self._window(time_step)] - data.xpos[self.tracked]).reshape(-1)

    def _rel_bodies_pos_local(self, data, reference, time_step):
        delta = reference.body_positions[self._window(time_step)] - data.xpos[self.tracked]
        return (delta @ data.xmat[self.root].reshape(3, 3)).reshape(-1)

    def _rel_bodies_quats(self, data, reference, time_step):
        return quat_diff(data.xquat[self.tracked], reference.body_quaternions[self._window(time_step)]).reshape(-1)

    def _rel_joints(self, data, reference, time_step):
        delta = reference.joints[self._window(time_step)] - data.qpos[self.joint_qpos]
        return delta[:, self.mocap_to_actuator].reshape(-1)

    def _rel_root_pos_local(self, data, reference, time_step):
        delta = reference.position[self._window(time_step)] - data.qpos[0:3]
        return (delta @ data.xmat[self.root].reshape(3, 3)).reshape(-1)

    def _rel_root_quat(self, data, reference, time_step):
        return quat_diff(data.qpos[3:7], reference.quaternion[self._window(time_step)]).reshape(-1)

    def _ego_bodies_quats(self, data, reference, time_step):
        steps = self._window(time_step)
        return quat_diff(reference.quaternion[steps][:, None, :], reference.body_quaternions[steps]).reshape(-1)
