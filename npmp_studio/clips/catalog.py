"""Clip metadata: CMU descriptions and categories, snippet cutting, mirrored copies, splits."""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import math
import re
from collections import defaultdict
from pathlib import Path

from npmp_studio.clips.mirror import mirror_qpos
from npmp_studio.clips.trajectory import ReferenceTrajectory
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
        info = dataclasses.replace(
            clip.info, name=f"{clip.name}_s{k}", parent=clip.name, start_frame=clip.info.start_frame + start
        )
        snippets.append(ReferenceTrajectory(qpos=clip.qpos[start:stop].copy(), info=info, dt_s=clip.dt_s))
    return snippets


def mirrored_copy(clip: ReferenceTrajectory) -> ReferenceTrajectory:
    """The left/right mirror image, named ``<name>_mirror`` and marked ``mirrored``."""
    info = dataclasses.replace(clip.info, name=f"{clip.name}_mirror", mirrored=True)
    return ReferenceTrajectory(qpos=mirror_qpos(load_humanoid(), clip.qpos), info=info, dt_s=clip.dt_s)


def _stable_rank(name: str) -> str:
    return hashlib.sha1(name.encode()).hexdigest()


def assign_splits(clips: list[ReferenceTrajectory], fraction: float = HELD_OUT_FRACTION) -> list[ReferenceTrajectory]:
    """Deterministic, category-stratified split by source clip.

    Snippets and mirrors of one source clip share its split, so nothing held out leaks into
    training. In each category, ``round(fraction * n)`` source clips (ordered by a hash of their
    name) are held out.
    """
    by_category: dict[str, set[str]] = defaultdict(set)
    for clip in clips:
        by_category[clip.info.category].add(_source_key(clip))
    held_out: set[str] = set()
    for keys in by_category.values():
        ranked = sorted(keys, key=_stable_rank)
        held_out.update(ranked[: int(round(fraction * len(ranked)))])
    return [clip.with_info(split="held_out" if _source_key(clip) in held_out else "train") for clip in clips]


def _source_key(clip: ReferenceTrajectory) -> str:
    return clip.info.source
