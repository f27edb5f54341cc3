"""The reference a tracking episode follows: every per-frame feature dm_control's task reads.

dm_control's tracking task does not recompute the reference from joint angles: it reads the
stored features of the clip (``walkers/walker_0/<field>`` of the library file, float32 on disk,
float64 in memory). :meth:`ReferenceFeatures.from_library` reads the same numbers, so reward,
termination and reference observations agree with dm_control's to rounding. For a trajectory
that is not in a library (an expert's rollout, an edited clip) :meth:`from_trajectory` computes
the features with :func:`npmp_studio.clips.features.compute_features`.

Usage::

    reference = ReferenceFeatures.from_library("assets/library.h5", "cmu_002_03")
    reference.body_positions.shape      # (T, 31, 3)
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from npmp_studio.clips.features import FEATURE_FIELDS, compute_features
from npmp_studio.clips.trajectory import ReferenceTrajectory
from npmp_studio.errors import LibraryError
from npmp_studio.humanoid import Humanoid, load_humanoid

_WALKER_GROUP = "walkers/walker_0"


@dataclass(frozen=True, eq=False)
class ReferenceFeatures:
    """Per-frame reference features of one clip, all float64, frame-major.

    Positions are world-frame unless noted; quaternions are wxyz; joint vectors are in
    dm_control's CMU mocap joint order (``Humanoid.joint_names``).
    """

    name: str
    dt_s: float
    position: np.ndarray
    """(T, 3) root position."""
    quaternion: np.ndarray
    """(T, 4) root orientation."""
    joints: np.ndarray
    """(T, 56) hinge angles (rad)."""
    center_of_mass: np.ndarray
    """(T, 3) walker centre of mass."""
    end_effectors: np.ndarray
    """(T, 4, 3) hands and feet relative to the root, in the root frame."""
    velocity: np.ndarray
    """(T, 3) root linear velocity (world frame)."""
    angular_velocity: np.ndarray
    """(T, 3) root angular velocity (root frame, as MuJoCo's free-joint ``qvel``)."""
    joints_velocity: np.ndarray
    """(T, 56) hinge velocities (rad/s)."""
    appendages: np.ndarray
    """(T, 5, 3) end effectors and head relative to the root, in the root frame."""
    body_positions: np.ndarray
    """(T, 31, 3) positions of ``Humanoid.tracking_body_names``."""
    body_quaternions: np.ndarray
    """(T, 31, 4) orientations of ``Humanoid.tracking_body_names``."""

    @functools.cached_property
    def unit_body_quaternions(self) -> np.ndarray:
        """(T, 31, 4) ``body_quaternions`` normalised (the stored ones are rounded to float32)."""
        return self.body_quaternions / np.linalg.norm(self.body_quaternions, axis=-1, keepdims=True)

    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[0])

    def qpos(self, step: int) -> np.ndarray:
        """(nq,) the reference state at ``step``: root position, root quaternion, joints."""
        return np.concatenate([self.position[step], self.quaternion[step], self.joints[step]])

    def qvel(self, step: int) -> np.ndarray:
        """(nv,) the reference velocity at ``step`` (what dm_control's task resets to)."""
        return np.concatenate(
            [self.velocity[step], self.angular_velocity[step], self.joints_velocity[step]]
        )

    @classmethod
    def from_arrays(cls, name: str, dt_s: float, arrays: dict[str, np.ndarray], body: Humanoid) -> "ReferenceFeatures":
        """Build from ``FEATURE_FIELDS`` arrays, each ``(T, D)`` or ``(T, ...)``."""
        num_frames = int(np.asarray(arrays["joints"]).shape[0])
        shapes = {
            "position": (3,),
            "quaternion": (4,),
            "joints": (body.num_joints,),
            "center_of_mass": (3,),
            "end_effectors": (len(body.end_effector_ids), 3),
            "velocity": (3,),
            "angular_velocity": (3,),
            "joints_velocity": (body.num_joints,),
            "appendages": (len(body.appendage_ids), 3),
            "body_positions": (len(body.tracking_body_ids), 3),
            "body_quaternions": (len(body.tracking_body_ids), 4),
        }
        values = {}
        for key, shape in shapes.items():
            array = np.asarray(arrays[key], dtype=np.float64)
            if array.size != num_frames * int(np.prod(shape)):
                raise LibraryError(
                    f"clip {name}: feature {key!r} has shape {array.shape}, expected ({num_frames}, {shape})"
                )
            values[key] = np.ascontiguousarray(array.reshape((num_frames,) + shape))
        return cls(name=name, dt_s=float(dt_s), **values)

    @classmethod
    def from_library(cls, path: str | Path, name: str) -> "ReferenceFeatures":
        """The stored features of clip ``name`` in a library file (dm_control's mocap layout)."""
        path = Path(path)
        try:
            with h5py.File(path, "r") as f:
                if name not in f:
                    raise KeyError(f"{path}: no clip named {name!r}")
                group = f[name]
                walker = group[_WALKER_GROUP]
                arrays = {key: np.asarray(walker[key]).T for key in FEATURE_FIELDS}  # stored (D, T)
                dt_s = float(group.attrs["dt"])
        except OSError as error:
            raise LibraryError(f"{path}: not a readable HDF5 file ({error})") from None
        return cls.from_arrays(name, dt_s, arrays, load_humanoid())

    @classmethod
    def from_trajectory(cls, clip: ReferenceTrajectory) -> "ReferenceFeatures":
        """Features computed from a trajectory's ``qpos`` (finite-difference velocities)."""
        body = load_humanoid()
        return cls.from_arrays(clip.name, clip.dt_s, compute_features(body, clip.qpos, clip.dt_s), body)
