"""The reference-trajectory type every importer ends in, and its per-clip metadata."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from npmp_studio.humanoid import CONTROL_DT_S


@dataclass(frozen=True)
class RetargetReport:
    """Quality of one imported clip, measured after retargeting and grounding."""

    mean_keypoint_error_cm: float
    max_keypoint_error_cm: float
    max_foot_penetration_cm: float
    foot_skate_cm_per_s: float
    """Mean horizontal speed of feet labelled in stance (low and slow), over stance frames."""
    clamped_frames: int
    """Frames in which at least one joint sits at (within 1e-3 rad of) its limit."""
    notes: dict = field(default_factory=dict)
    """What the importer detected (units, up axis, T-pose, rig preset, scale, ...)."""

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class ClipInfo:
    """Library metadata of one clip (stored as HDF5 attributes beside its trajectory)."""

    name: str
    source: str
    """Source file name (relative to the data folder when it came from there)."""
    format: str
    """``amc``, ``bvh``, ``deepmimic`` or ``hdf5``."""
    description: str = ""
    category: str = "other"
    split: str = "train"
    """``train`` or ``held_out``."""
    parent: str = ""
    """The full clip a snippet was cut from (empty when not cut)."""
    start_frame: int = 0
    """First frame of this snippet in ``parent``."""
    mirrored: bool = False
    report: RetargetReport | None = None


@dataclass(frozen=True)
class ReferenceTrajectory:
    """A kinematic reference for the humanoid, sampled every ``dt_s`` seconds.

    ``qpos`` is ``(T, 63)``: root position (3), root quaternion wxyz (4), 56 joint angles in
    dm_control's CMU mocap joint order (see :class:`npmp_studio.humanoid.Humanoid`).
    """

    qpos: np.ndarray
    info: ClipInfo
    dt_s: float = CONTROL_DT_S
    mocap_keypoints_m: np.ndarray | None = field(default=None, compare=False)
    """(T, 18, 3) the mocap's keypoints (``KEYPOINT_NAMES`` order; NaN where the source rig has
    none), bones at the humanoid's lengths and grounded as the clip is: what keypoint errors
    are measured against, here and in later stages. Stored under ``<clip>/npmp/``."""

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def num_frames(self) -> int:
        return int(self.qpos.shape[0])

    @property
    def duration_s(self) -> float:
        return self.num_frames * self.dt_s

    def with_info(self, **changes) -> "ReferenceTrajectory":
        return dataclasses.replace(self, info=dataclasses.replace(self.info, **changes))
