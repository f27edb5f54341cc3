"""What a keypoint-based importer (BVH, DeepMimic) hands to retargeting."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from npmp_studio.clips.keypoints import KEYPOINT_NAMES, REQUIRED_KEYPOINTS
from npmp_studio.errors import MalformedFileError


@dataclass(frozen=True)
class SourceMotion:
    """A source motion as canonical keypoint positions in the world.

    Conventions (the importer's job to establish, by detection rather than assumption):
    metres, right-handed, z up, the ground at z = 0 only approximately (retargeting grounds the
    feet), leading T-pose frame already dropped. Heading is arbitrary.
    """

    name: str
    source_path: str
    format: str
    """``"bvh"`` or ``"deepmimic"``."""
    fps: float
    keypoints_m: np.ndarray
    """(T, K, 3) positions of ``keypoint_names`` per frame."""
    keypoint_names: tuple[str, ...]
    detection: dict[str, object] = field(default_factory=dict)
    """What was detected, for the report: e.g. ``{"units": "cm", "up_axis": "y",
    "t_pose_dropped": True, "rig_preset": "character_creator"}``."""
    root_height_lost: bool = False
    """True when the source's pelvis height never changes (lost in conversion): retargeting
    then grounds the feet in every frame instead of trusting the pelvis height."""

    def __post_init__(self) -> None:
        positions = np.asarray(self.keypoints_m)
        if positions.ndim != 3 or positions.shape[1:] != (len(self.keypoint_names), 3):
            raise MalformedFileError(
                self.source_path,
                f"keypoints must be (T, {len(self.keypoint_names)}, 3), got {positions.shape}",
            )
        if positions.shape[0] < 2:
            raise MalformedFileError(
                self.source_path, f"needs at least 2 frames, found {positions.shape[0]}"
            )
        if not np.all(np.isfinite(positions)):
            raise MalformedFileError(self.source_path, "keypoint positions contain NaN or inf")
        unknown = [n for n in self.keypoint_names if n not in KEYPOINT_NAMES]
        if unknown:
            raise ValueError(f"unknown keypoint names {unknown}; expected some of {KEYPOINT_NAMES}")
        missing = [n for n in REQUIRED_KEYPOINTS if n not in self.keypoint_names]
        if missing:
            raise MalformedFileError(self.source_path, f"the rig gives no {missing}")
        if self.fps <= 0:
            raise MalformedFileError(self.source_path, f"frame rate must be positive, got {self.fps}")

    @property
    def num_frames(self) -> int:
        return int(self.keypoints_m.shape[0])

    def keypoint(self, name: str) -> np.ndarray:
        """(T, 3) positions of one keypoint."""
        return self.keypoints_m[:, self.keypoint_names.index(name)]
