"""Clip metadata: CMU descriptions and categories, snippet cutting, mirrored copies, splits."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import math
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

from npmp_studio.clips.keypoints import KEYPOINT_NAMES, mirror_name
from npmp_studio.clips.mirror import WORLD_REFLECTION, mirror_qpos
from npmp_studio.clips.retarget import keypoint_errors_cm
from npmp_studio.clips.report import measure
from npmp_studio.clips.trajectory import ReferenceTrajectory, RetargetReport
from npmp_studio.humanoid import load_humanoid

# Ordered: the first keyword found in a description (or DeepMimic clip name) wins.
CATEGORY_KEYWORDS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("acrobatics", ("flip", "cartwheel", "roll", "handspring")),
    ("getup", ("getup", "get up", "rise")),
    ("crawl", ("crawl",)),
    ("dance", ("dance", "spin")),
    ("kick", ("kick",)),
    ("punch", ("punch", "strike", "box", "swordplay")),
    ("jump", ("jump", "hop", "leap")),
    ("run", ("run", "jog")),
    ("walk", ("walk", "stride")),
    ("playground", ("playground", "climb", "swing")),
    ("sports", ("basketball", "dribble", "shoot", "soccer", "golf")),
)
HELD_OUT_FRACTION = 0.1
SNIPPET_MAX_S = 6.0
SNIPPET_MIN_S = 2.0


def categorise(text: str) -> str:
    lowered = text.lower().replace("_", " ")
    for category, keywords in CATEGORY_KEYWORDS:
        if any(keyword in lowered for keyword in keywords):
            return category
    return "other"


def read_cmu_index(path: str | Path) -> dict[tuple[int, int], str]:
    """``(subject, trial) -> description`` from the CMU index CSV."""
    descriptions = {}
    with open(path, newline="", encoding="utf-8", errors="replace") as f:
        for row in csv.DictReader(f):
            try:
                descriptions[(int(row["Subject"]), int(row["Trial #"]))] = row["Motion Description"].strip()
            except (KeyError, ValueError):
                continue
    return descriptions


def cmu_trial_of(path: str | Path) -> tuple[int, int] | None:
    """CMU subject and trial from names like ``002_01.bvh`` or ``02_01.amc``."""
    match = re.fullmatch(r"(\d+)_(\d+)", Path(path).stem)
    return (int(match.group(1)), int(match.group(2))) if match else None


def cut_snippets(clip: ReferenceTrajectory) -> list[ReferenceTrajectory]:
    """Clips longer than 6 s become equal snippets of 2-6 s (``<name>_s<k>``), as in the paper."""
    if clip.duration_s <= SNIPPET_MAX_S:
        return [clip]
    count = math.ceil(clip.duration_s / SNIPPET_MAX_S)
    bounds = [round(k * clip.num_frames / count) for k in range(count + 1)]
    snippets = []
    for k in range(count):
        start, stop = bounds[k], bounds[k + 1]
        qpos = clip.qpos[start:stop].copy()
        keypoints = None if clip.mocap_keypoints_m is None else clip.mocap_keypoints_m[start:stop]
        info = dataclasses.replace(
            clip.info,
            name=f"{clip.name}_s{k}",
            parent=clip.name,
            start_frame=clip.info.start_frame + start,
            report=_snippet_report(clip, qpos, keypoints),
        )
        snippets.append(ReferenceTrajectory(qpos=qpos, info=info, dt_s=clip.dt_s, mocap_keypoints_m=keypoints))
    return snippets


def _snippet_report(clip: ReferenceTrajectory, qpos: np.ndarray, keypoints: np.ndarray | None) -> RetargetReport | None:
    """The parent's report measured again on the snippet's own frames."""
    if clip.info.report is None:
        return None
    notes = clip.info.report.notes
    body = load_humanoid()
    errors = None if keypoints is None else keypoint_errors_cm(body, qpos, keypoints)
    return measure(
        body, qpos, clip.dt_s, keypoint_error_cm=errors,
        limit_margin_rad=float(notes.get("limit_margin_rad", 0.0)), notes=notes,
    )


def mirrored_copy(clip: ReferenceTrajectory) -> ReferenceTrajectory:
    """The left/right mirror image, named ``<name>_mirror`` and marked ``mirrored``."""
    info = dataclasses.replace(clip.info, name=f"{clip.name}_mirror", mirrored=True)
    keypoints = None
    if clip.mocap_keypoints_m is not None:  # reflect the world and swap sides
        swap = [KEYPOINT_NAMES.index(mirror_name(n)) for n in KEYPOINT_NAMES]
        keypoints = (clip.mocap_keypoints_m @ WORLD_REFLECTION)[:, swap]
    return ReferenceTrajectory(qpos=mirror_qpos(load_humanoid(), clip.qpos), info=info, dt_s=clip.dt_s, mocap_keypoints_m=keypoints)


def _stable_rank(name: str) -> str:
    return hashlib.sha1(name.encode()).hexdigest()


def assign_splits(clips: list[ReferenceTrajectory], fraction: float = HELD_OUT_FRACTION) -> list[ReferenceTrajectory]:
    """Deterministic, category-stratified split by source clip.

    Snippets and mirrors of one source clip share its split, so nothing held out leaks into
    training. ``round(fraction * sources)`` source clips are held out in all, shared among the
    categories in proportion to their size (largest remainder); within a category the clips
    are taken in the order of a hash of their name.
    """
    by_category: dict[str, list[str]] = defaultdict(list)
    for clip in clips:
        key = _source_key(clip)
        if key not in by_category[clip.info.category]:
            by_category[clip.info.category].append(key)
    total = sum(len(keys) for keys in by_category.values())
    quotas = {category: fraction * len(keys) for category, keys in by_category.items()}
    counts = {category: int(quota) for category, quota in quotas.items()}
    remaining = int(round(fraction * total)) - sum(counts.values())
    for category in sorted(quotas, key=lambda c: (-(quotas[c] - counts[c]), c))[: max(remaining, 0)]:
        counts[category] += 1
    held_out: set[str] = set()
    for category, keys in by_category.items():
        held_out.update(sorted(keys, key=_stable_rank)[: counts[category]])
    return [clip.with_info(split="held_out" if _source_key(clip) in held_out else "train") for clip in clips]


def _source_key(clip: ReferenceTrajectory) -> str:
    return clip.info.source
