"""Shared fixtures: real files from ../shared/data and a small library built from them once."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from npmp_studio.facade import find_data_dir

DATA = find_data_dir()
AMC_WALK = DATA / "amc" / "walk_1.amc"
BVH_DIR = DATA / "cmu_bvh_iclone"
DEEPMIMIC_DIR = DATA / "deepmimic"
SMALL_FILES = (BVH_DIR / "002_03.bvh", DEEPMIMIC_DIR / "humanoid3d_walk.txt", AMC_WALK)


def require_data() -> None:
    if not DATA.is_dir():
        pytest.skip(f"shared data folder {DATA} is not present")


@pytest.fixture(scope="session")
def small_library(tmp_path_factory) -> Path:
    """A library of three short real clips (one per keypoint/angle importer)."""
    require_data()
    from npmp_studio.facade import Studio

    path = tmp_path_factory.mktemp("lib") / "small.h5"
    result = Studio(path).import_files(list(SMALL_FILES), progress=False)
    assert not result.errors, result.errors
    return path


def short_expert(name: str, steps: int):
    """The shipped expert nominal of ``name`` cut to its first ``steps`` control steps, with TVLQR
    gains fitted along it (seconds, not the minutes of the MPC)."""
    import json

    import numpy as np

    from npmp_studio.experts.feedback import FeedbackPolicy
    from npmp_studio.experts.stage import Expert, ExpertConfig, feedback_for_clip
    from npmp_studio.facade import DEFAULT_REFERENCES, REPO_ROOT

    with np.load(REPO_ROOT / "assets" / "experts" / f"{name}.npz") as nominal:
        states, controls = nominal["states"][: steps + 1].astype(float), nominal["controls"][:steps].astype(float)
    record = {r["clip"]: r for r in json.loads((REPO_ROOT / "assets" / "experts.json").read_text())}[name]
    fitted = feedback_for_clip(DEFAULT_REFERENCES, name, record, states, controls, ExpertConfig(rollouts=1))
    return Expert(name, fitted["record"], FeedbackPolicy(states[:-1], controls, fitted["gains"]))


@pytest.fixture(scope="session")
def walk_expert():
    require_data()
    return short_expert("cmu_007_08", 1000)


@pytest.fixture(scope="session")
def jog_expert():
    require_data()
    return short_expert("deepmimic_jog", 40)
