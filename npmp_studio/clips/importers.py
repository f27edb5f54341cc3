"""One entry point for every motion format: detect, import, end in ``ReferenceTrajectory``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from npmp_studio.clips.amc import looks_like_amc, read_amc
from npmp_studio.clips.bvh import looks_like_bvh, read_bvh
from npmp_studio.clips.catalog import categorise, cmu_trial_of
from npmp_studio.clips.deepmimic import looks_like_deepmimic, read_deepmimic
from npmp_studio.clips.library import read_foreign_hdf5
from npmp_studio.clips.report import measure
from npmp_studio.clips.retarget import RetargetConfig, retarget
from npmp_studio.clips.trajectory import ClipInfo, ReferenceTrajectory
from npmp_studio.errors import ClipImportError, MalformedFileError, UnknownFormatError
from npmp_studio.humanoid import load_humanoid

FORMATS = ("amc", "bvh", "deepmimic", "hdf5")


@dataclass(frozen=True)
class ImportOptions:
    retarget: RetargetConfig = RetargetConfig()
    bone_map: dict[str, str] | None = None
    """Canonical keypoint -> bone name, overriding the BVH presets."""
    descriptions: dict[tuple[int, int], str] | None = None
    """CMU ``(subject, trial) -> description`` (from ``cmu_index.csv``)."""


def detect_format(path: str | Path) -> str:
    """``amc``, ``bvh``, ``deepmimic`` or ``hdf5``, from the file's content (not only its suffix)."""
    path = Path(path)
    if not path.exists():
        raise ClipImportError(path, "no such file")
    if not path.is_file():
        raise ClipImportError(path, "not a regular file")
    if path.stat().st_size == 0:
        raise MalformedFileError(path, "the file is empty")
    with open(path, "rb") as f:
        head = f.read(8)
    if head.startswith(b"\x89HDF\r\n\x1a\n"):
        return "hdf5"
    if looks_like_bvh(path):
        return "bvh"
    if looks_like_deepmimic(path):
        return "deepmimic"
    if looks_like_amc(path):
        return "amc"
    raise UnknownFormatError(path, f"not a recognised motion file (supported: {', '.join(FORMATS)})")


def _info(path: Path, name: str, fmt: str, report, options: ImportOptions) -> ClipInfo:
    description = ""
    trial = cmu_trial_of(path)
    if trial is not None and options.descriptions:
        description = options.descriptions.get(trial, "")
    category = categorise(description or name)
    return ClipInfo(name=name, source=path.name, format=fmt, description=description, category=category, report=report)


def import_file(path: str | Path, options: ImportOptions = ImportOptions()) -> list[ReferenceTrajectory]:
    """Every clip in one file (one, except for HDF5 libraries), full length, not yet cut."""
    path = Path(path)
    fmt = detect_format(path)
    if fmt == "hdf5":
        return [_with_foot_report(clip, options) for clip in read_foreign_hdf5(path)]
    if fmt == "amc":
        qpos, report, keypoints = read_amc(path, dt_s=options.retarget.dt_s, grounding=options.retarget.grounding)
        name = path.stem
    else:
        if fmt == "bvh":
            source = read_bvh(path, mapping=options.bone_map)
        else:
            source = read_deepmimic(path)
        qpos, report, keypoints = retarget(source, options.retarget)
        name = source.name
    prefix = {"amc": "amc", "bvh": "cmu", "deepmimic": "deepmimic"}[fmt]
    clip_name = f"{prefix}_{name}"
    info = _info(path, clip_name, fmt, report, options)
    return [ReferenceTrajectory(qpos=qpos, info=info, dt_s=options.retarget.dt_s, mocap_keypoints_m=keypoints)]


def _with_foot_report(clip: ReferenceTrajectory, options: ImportOptions) -> ReferenceTrajectory:
    """Clips from another library carry no source keypoints: report feet and limits only."""
    if clip.info.report is not None:
        return clip
    report = measure(
        load_humanoid(), clip.qpos, clip.dt_s, keypoint_error_cm=None, limit_margin_rad=0.0,
        notes={"keypoint_error": "not applicable: no source keypoints"}, grounding=options.retarget.grounding,
    )
    return clip.with_info(report=report)


def load_bone_map(path: str | Path) -> dict[str, str]:
    """A JSON object of canonical keypoint -> bone name."""
    path = Path(path)
    try:
        mapping = json.loads(path.read_text())
    except FileNotFoundError:
        raise ClipImportError(path, "no such bone-map file") from None
    except json.JSONDecodeError as error:
        raise MalformedFileError(path, f"bone map is not valid JSON ({error})") from None
    if not isinstance(mapping, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()):
        raise MalformedFileError(path, "bone map must be a JSON object of keypoint name -> bone name")
    return mapping
