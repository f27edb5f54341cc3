"""The keypoint skeleton that every source rig is mapped onto before inverse kinematics.

Each keypoint is the origin of one humanoid body (a joint centre), so a source rig only needs to
say which of its joints sits at each of these places. ``KEYPOINT_PARENT`` gives the tree used to
rescale source bones to the humanoid's bone lengths.
"""

from __future__ import annotations

KEYPOINT_BODY: dict[str, str] = {
    "pelvis": "root",
    "left_hip": "lfemur",
    "left_knee": "ltibia",
    "left_ankle": "lfoot",
    "left_toe": "ltoes",
    "right_hip": "rfemur",
    "right_knee": "rtibia",
    "right_ankle": "rfoot",
    "right_toe": "rtoes",
    "chest": "thorax",
    "neck": "lowerneck",
    "head": "head",
    "left_shoulder": "lhumerus",
    "left_elbow": "lradius",
    "left_wrist": "lwrist",
    "right_shoulder": "rhumerus",
    "right_elbow": "rradius",
    "right_wrist": "rwrist",
}
"""Canonical keypoint name -> humanoid body (without ``walker/``) whose origin it is."""

KEYPOINT_NAMES: tuple[str, ...] = tuple(KEYPOINT_BODY)

KEYPOINT_PARENT: dict[str, str | None] = {
    "pelvis": None,
    "left_hip": "pelvis",
    "left_knee": "left_hip",
    "left_ankle": "left_knee",
    "left_toe": "left_ankle",
    "right_hip": "pelvis",
    "right_knee": "right_hip",
    "right_ankle": "right_knee",
    "right_toe": "right_ankle",
    "chest": "pelvis",
    "neck": "chest",
    "head": "neck",
    "left_shoulder": "neck",
    "left_elbow": "left_shoulder",
    "left_wrist": "left_elbow",
    "right_shoulder": "neck",
    "right_elbow": "right_shoulder",
    "right_wrist": "right_elbow",
}

REQUIRED_KEYPOINTS: tuple[str, ...] = (
    "pelvis",
    "left_hip",
    "left_knee",
    "left_ankle",
    "right_hip",
    "right_knee",
    "right_ankle",
)
"""A source must give at least these; the rest are used when present."""


def mirror_name(name: str) -> str:
    """``left_knee`` <-> ``right_knee``; central keypoints map to themselves."""
    if name.startswith("left_"):
        return "right_" + name[5:]
    if name.startswith("right_"):
        return "left_" + name[6:]
    return name
