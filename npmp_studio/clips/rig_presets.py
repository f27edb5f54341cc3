"""Bone-name presets that map a BVH rig's joints onto the canonical keypoints.

Each preset lists, per canonical keypoint (see :mod:`npmp_studio.clips.keypoints`), candidate
bone names in order of preference. A keypoint is the *origin* of a humanoid body, i.e. a joint
centre, so each candidate is the bone whose head (joint) sits at that place.

Names are matched case-insensitively after stripping namespace prefixes (``mixamorig:Hips``,
``Armature|Hips``), the 3ds Max ``Bip01`` prefix and separators (``_``, ``-``, ``.``, spaces), so
``mixamorig:LeftUpLeg``, ``left_up_leg`` and ``LEFTUPLEG`` are the same name.

Preset choice (:func:`choose_preset`) resolves every preset against the rig's bones and keeps
the one that maps all :data:`REQUIRED_KEYPOINTS` and the most keypoints overall (ties go to the
earlier preset). Limb chains are checked against the hierarchy: a knee candidate must be a
descendant of the chosen hip bone, and so on, so a mis-named bone elsewhere in the tree is
skipped rather than silently used.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from npmp_studio.clips.keypoints import KEYPOINT_NAMES, REQUIRED_KEYPOINTS


@dataclass(frozen=True)
class RigPreset:
    name: str
    description: str
    candidates: Mapping[str, tuple[str, ...]]
    """Canonical keypoint -> candidate bone names, most preferred first."""
    signature: tuple[str, ...] = ()
    """Bones typical of this rig only; break ties between presets that map as many keypoints.
    A name ending in ``*`` matches raw bone names starting with it (``mixamorig*``)."""


def _sides(template: Mapping[str, tuple[str, ...]]) -> dict[str, tuple[str, ...]]:
    """Expand ``{"{side}_knee": ("{S}Knee", "{Side}Leg")}`` into left and right entries.

    ``{S}`` is ``L``/``R``, ``{Side}`` is ``Left``/``Right``.
    """
    out: dict[str, tuple[str, ...]] = {}
    for key, names in template.items():
        if "{side}" not in key:
            out[key] = tuple(names)
            continue
        for side, s, full in (("left", "L", "Left"), ("right", "R", "Right")):
            out[key.format(side=side)] = tuple(
                n.format(S=s, Side=full) for n in names
            )
    return out


CHARACTER_CREATOR = RigPreset(
    name="character_creator",
    description=(
        "Reallusion Character Creator / iClone CC_Base rig (e.g. the CMU iClone conversion). "
        "Hip = CC_Base_Hip (pelvis centre); thigh/calf/foot/toe-base heads are the hip, knee, "
        "ankle and toe joints; CC_Base_Spine02 (~0.27 m above the hip) is the thorax; "
        "CC_Base_NeckTwist01 is the base of the neck; CC_Base_Head the base of the skull; "
        "upper arm / forearm / hand heads are shoulder, elbow and wrist."
    ),
    candidates=_sides(
        {
            "pelvis": ("CC_Base_Hip", "CC_Base_Pelvis"),
            "{side}_hip": ("CC_Base_{S}_Thigh",),
            "{side}_knee": ("CC_Base_{S}_Calf",),
            "{side}_ankle": ("CC_Base_{S}_Foot",),
            "{side}_toe": ("CC_Base_{S}_ToeBase",),
            "chest": ("CC_Base_Spine02", "CC_Base_Spine01"),
            "neck": ("CC_Base_NeckTwist01", "CC_Base_NeckTwist02"),
            "head": ("CC_Base_Head",),
            "{side}_shoulder": ("CC_Base_{S}_Upperarm",),
            "{side}_elbow": ("CC_Base_{S}_Forearm",),
            "{side}_wrist": ("CC_Base_{S}_Hand",),
        }
    ),
)

CMU_BVH = RigPreset(
    name="cmu_bvh",
    description=(
        "The usual CMU BVH conversions (Hips, LHipJoint, LeftUpLeg, LeftLeg, LeftFoot, "
        "LeftToeBase, LowerBack, Spine, Spine1, Neck, Neck1, Head, LeftShoulder = clavicle, "
        "LeftArm = shoulder joint, LeftForeArm, LeftHand)."
    ),
    candidates=_sides(
        {
            "pelvis": ("Hips", "Hip", "Pelvis", "Root"),
            "{side}_hip": ("{Side}UpLeg", "{Side}Hip", "{Side}Thigh", "{Side}Femur"),
            "{side}_knee": ("{Side}Leg", "{Side}Knee", "{Side}Shin", "{Side}LowLeg", "{Side}Tibia"),
            "{side}_ankle": ("{Side}Foot", "{Side}Ankle"),
            "{side}_toe": ("{Side}ToeBase", "{Side}Toe", "{Side}Toes"),
            # CMU: Spine1 = thorax, Neck = lowerneck, Head = head.
            "chest": ("Spine1", "Chest", "Thorax", "Spine"),
            "neck": ("Neck", "LowerNeck", "Neck1"),
            "head": ("Head",),
            # CMU: LeftShoulder is the clavicle and LeftArm the shoulder joint; a rig without
            # LeftArm/LeftUpArm names its shoulder joint LeftShoulder.
            "{side}_shoulder": (
                "{Side}Arm", "{Side}UpArm", "{Side}UpperArm", "{Side}Humerus", "{Side}Shoulder",
            ),
            "{side}_elbow": ("{Side}ForeArm", "{Side}Elbow", "{Side}LowArm", "{Side}Radius"),
            "{side}_wrist": ("{Side}Hand", "{Side}Wrist"),
        }
    ),
    signature=("LHipJoint", "RHipJoint", "LowerBack", "Neck1"),
)

MIXAMO = RigPreset(
    name="mixamo",
    description=(
        "Mixamo-style rigs (mixamorig:Hips, Spine, Spine1, Spine2, Neck, Head, LeftShoulder = "
        "clavicle, LeftArm, LeftForeArm, LeftHand, LeftUpLeg, LeftLeg, LeftFoot, LeftToeBase); "
        "the 'mixamorig:' prefix is stripped. Spine2 is the thorax."
    ),
    candidates={
        **CMU_BVH.candidates,
        "chest": ("Spine2", "Spine1", "Chest", "Spine"),
    },
    signature=("mixamorig*", "Spine2"),
)

GENERIC_HIPS = RigPreset(
    name="generic_joint_names",
    description=(
        "Rigs named by joints (Hips/Pelvis, LeftHip, LeftKnee, LeftAnkle, LeftToe, Chest, Neck, "
        "Head, LeftShoulder, LeftElbow, LeftWrist), also L_/R_ and Left_/Right_ spellings."
    ),
    candidates=_sides(
        {
            "pelvis": ("Hips", "Hip", "Pelvis", "Root"),
            "{side}_hip": ("{Side}Hip", "{S}Hip", "{Side}UpLeg", "{S}UpLeg", "{Side}Thigh", "{S}Thigh"),
            "{side}_knee": ("{Side}Knee", "{S}Knee", "{Side}Leg", "{S}Leg", "{Side}Shin", "{S}Shin"),
            "{side}_ankle": ("{Side}Ankle", "{S}Ankle", "{Side}Foot", "{S}Foot"),
            "{side}_toe": ("{Side}Toe", "{S}Toe", "{Side}ToeBase", "{S}ToeBase", "{Side}Toes", "{S}Toes"),
            "chest": ("Chest", "UpperChest", "Spine2", "Spine1", "Thorax", "Spine"),
            "neck": ("Neck", "LowerNeck", "Neck1"),
            "head": ("Head",),
            "{side}_shoulder": (
                "{Side}UpperArm", "{S}UpperArm", "{Side}Arm", "{S}Arm", "{Side}Shoulder", "{S}Shoulder",
            ),
            "{side}_elbow": ("{Side}Elbow", "{S}Elbow", "{Side}ForeArm", "{S}ForeArm", "{Side}LowerArm", "{S}LowerArm"),
            "{side}_wrist": ("{Side}Wrist", "{S}Wrist", "{Side}Hand", "{S}Hand"),
        }
    ),
)

MAX_BIPED = RigPreset(
    name="3dsmax_biped",
    description="3ds Max Biped (Bip01 Pelvis, Bip01 L Thigh, Bip01 L Calf, Bip01 L Foot, ...).",
    candidates=_sides(
        {
            "pelvis": ("Pelvis", "Bip01"),
            "{side}_hip": ("{S}Thigh",),
            "{side}_knee": ("{S}Calf",),
            "{side}_ankle": ("{S}Foot",),
            "{side}_toe": ("{S}Toe0",),
            "chest": ("Spine2", "Spine1", "Spine"),
            "neck": ("Neck",),
            "head": ("Head",),
            "{side}_shoulder": ("{S}UpperArm",),
            "{side}_elbow": ("{S}Forearm",),
            "{side}_wrist": ("{S}Hand",),
        }
    ),
    signature=("Bip01*", "Bip001*"),
)

PRESETS: dict[str, RigPreset] = {
    p.name: p for p in (CHARACTER_CREATOR, CMU_BVH, MIXAMO, GENERIC_HIPS, MAX_BIPED)
}
"""All presets, in tie-break order."""

CHAIN_PARENT: dict[str, str] = {
    "left_knee": "left_hip",
    "left_ankle": "left_knee",
    "left_toe": "left_ankle",
    "right_knee": "right_hip",
    "right_ankle": "right_knee",
    "right_toe": "right_ankle",
    "neck": "chest",
    "head": "neck",
    "left_elbow": "left_shoulder",
    "left_wrist": "left_elbow",
    "right_elbow": "right_shoulder",
    "right_wrist": "right_elbow",
}
"""Keypoint -> keypoint whose bone must be a (strict) ancestor of its bone. Every other
keypoint's bone must descend from the pelvis bone. (Shoulders hang off the clavicles, not the
neck, in most rigs, so they are only checked against the pelvis.)"""

_PREFIX = re.compile(r"^.*[:|]")  # namespaces: "mixamorig:Hips", "Armature|Hips"
_BIP = re.compile(r"^bip\d*(?=[\s_.\-]|$)", re.IGNORECASE)  # "Bip01 L Thigh", "Bip01_Pelvis"
_SEPARATORS = re.compile(r"[\s_.\-]+")


def normalize_bone_name(name: str) -> str:
    """Case- and prefix-insensitive key: ``mixamorig:Left_UpLeg`` -> ``leftupleg``."""
    stripped = _PREFIX.sub("", name.strip())
    stripped = _BIP.sub("", stripped)
    key = _SEPARATORS.sub("", stripped).lower()
    if key.startswith("mixamorig"):  # "mixamorigHips" (colon lost by an exporter)
        key = key[len("mixamorig"):]
    return key


def _index(bone_names: Iterable[str]) -> dict[str, str]:
    """Normalised name -> first bone with that name (the file's own spelling)."""
    index: dict[str, str] = {}
    for bone in bone_names:
        index.setdefault(normalize_bone_name(bone), bone)
    return index


def find_bone(bone_names: Iterable[str], wanted: str) -> str | None:
    """The rig's bone whose name matches ``wanted`` (exactly first, then normalised)."""
    names = list(bone_names)
    if wanted in names:
        return wanted
    return _index(names).get(normalize_bone_name(wanted))


def _is_ancestor(ancestor: str, bone: str, parents: Mapping[str, str | None]) -> bool:
    node = parents.get(bone)
    seen = 0
    while node is not None and seen <= len(parents):
        if node == ancestor:
            return True
        node = parents.get(node)
        seen += 1
    return False


def resolve_preset(
    preset: RigPreset,
    bone_names: Iterable[str],
    parents: Mapping[str, str | None] | None = None,
) -> dict[str, str]:
    """Keypoint -> bone for every keypoint of ``preset`` that the rig has.

    With ``parents`` (bone -> parent bone or None), candidates that break the limb chain
    (see :data:`CHAIN_PARENT`) are skipped.
    """
    index = _index(bone_names)
    mapping: dict[str, str] = {}
    for keypoint in KEYPOINT_NAMES:  # parents come before children in this order
        for candidate in preset.candidates.get(keypoint, ()):
            bone = index.get(normalize_bone_name(candidate))
            if bone is None or bone in mapping.values():
                continue
            if parents is not None and keypoint != "pelvis":
                above = mapping.get(CHAIN_PARENT.get(keypoint, "pelvis"))
                if above is None:
                    above = mapping.get("pelvis")
                if above is not None and not _is_ancestor(above, bone, parents):
                    continue
            mapping[keypoint] = bone
            break
    return mapping


def _signature_hits(preset: RigPreset, bone_names: list[str]) -> int:
    lowered = [b.lower() for b in bone_names]
    index = _index(bone_names)
    hits = 0
    for sig in preset.signature:
        if sig.endswith("*"):
            hits += any(b.startswith(sig[:-1].lower()) for b in lowered)
        else:
            hits += normalize_bone_name(sig) in index
    return hits


def choose_preset(
    bone_names: Iterable[str],
    parents: Mapping[str, str | None] | None = None,
) -> tuple[str | None, dict[str, str]]:
    """Pick the preset for a rig from its bone names.

    Returns ``(preset_name, mapping)`` for the preset that maps every required keypoint and the
    most keypoints overall; when none maps every required keypoint, ``(None, best_partial)``
    where ``best_partial`` is the mapping of the preset that got the most keypoints (so that a
    user mapping can complete it).
    """
    names = list(bone_names)
    best_full: tuple[tuple[int, int], str, dict[str, str]] | None = None
    best_partial: tuple[tuple[int, int], str, dict[str, str]] | None = None
    for preset in PRESETS.values():
        mapping = resolve_preset(preset, names, parents)
        score = (len(mapping), _signature_hits(preset, names))
        if best_partial is None or score > best_partial[0]:
            best_partial = (score, preset.name, mapping)
        if all(k in mapping for k in REQUIRED_KEYPOINTS):
            if best_full is None or score > best_full[0]:
                best_full = (score, preset.name, mapping)
    if best_full is not None:
        return best_full[1], best_full[2]
    assert best_partial is not None
    return None, best_partial[2]
