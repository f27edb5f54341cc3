"""Each importer on real shared files, ending in the same reference type with a quality report."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import AMC_WALK, BVH_DIR, DEEPMIMIC_DIR, require_data
from npmp_studio.clips.catalog import assign_splits, categorise, cut_snippets, mirrored_copy
from npmp_studio.clips.features import body_positions
from npmp_studio.clips.importers import detect_format, import_file
from npmp_studio.clips.mirror import WORLD_REFLECTION, _swap_side
from npmp_studio.errors import ClipImportError, MalformedFileError, UnknownFormatError
from npmp_studio.humanoid import load_humanoid


@pytest.fixture(autouse=True)
def _data():
    require_data()


def _check_reference(clip, max_mean_error_cm=3.0):
    body = load_humanoid()
    assert clip.qpos.shape[1] == body.nq
    assert np.all(np.isfinite(clip.qpos))
    joints = clip.qpos[:, body.joint_qpos_adr]
    assert np.all(joints >= body.joint_range_rad[:, 0] - 1e-9)
    assert np.all(joints <= body.joint_range_rad[:, 1] + 1e-9)
    report = clip.info.report
    assert report.mean_keypoint_error_cm <= max_mean_error_cm
    assert report.max_foot_penetration_cm <= 1.0


def test_amc_walk_via_parse_amc():
    [clip] = import_file(AMC_WALK)
    assert clip.info.format == "amc"
    assert clip.num_frames == 114  # 3.42 s at 0.03 s
    _check_reference(clip)
    forward = clip.qpos[-1, :2] - clip.qpos[0, :2]
    assert np.linalg.norm(forward) > 2.0  # it walks a few metres


def test_bvh_walk_retargets_within_3cm():
    [clip] = import_file(BVH_DIR / "002_03.bvh")
    assert clip.info.format == "bvh" and clip.name == "cmu_002_03"
    assert clip.info.report.notes["rig_preset"] == "character_creator"
    assert clip.info.report.notes["units"] == "cm"
    _check_reference(clip)


def test_deepmimic_walk_retargets_within_3cm():
    [clip] = import_file(DEEPMIMIC_DIR / "humanoid3d_walk.txt")
    assert clip.info.format == "deepmimic" and clip.info.category == "walk"
    _check_reference(clip)
    assert clip.dt_s == pytest.approx(0.03)


def test_format_detection_by_content(tmp_path):
    assert detect_format(BVH_DIR / "002_03.bvh") == "bvh"
    assert detect_format(DEEPMIMIC_DIR / "humanoid3d_walk.txt") == "deepmimic"
    assert detect_format(AMC_WALK) == "amc"
    renamed = tmp_path / "motion.dat"
    renamed.write_bytes((BVH_DIR / "002_03.bvh").read_bytes())
    assert detect_format(renamed) == "bvh"
    junk = tmp_path / "junk.xyz"
    junk.write_text("hello world\n")
    with pytest.raises(UnknownFormatError, match="junk.xyz"):
        detect_format(junk)
    empty = tmp_path / "empty.bvh"
    empty.write_text("")
    with pytest.raises(MalformedFileError, match="empty"):
        import_file(empty)
    with pytest.raises(ClipImportError, match="no such file"):
        import_file(tmp_path / "missing.bvh")


def test_amc_with_nan_is_rejected(tmp_path):
    text = AMC_WALK.read_text().splitlines()
    for k, line in enumerate(text):
        if line.startswith("lfemur"):
            text[k] = "lfemur nan 0 0"
            break
    bad = tmp_path / "bad.amc"
    bad.write_text("\n".join(text))
    with pytest.raises(MalformedFileError, match="bad.amc.*NaN"):
        import_file(bad)


def test_snippets_cut_long_clips_into_2_to_6_seconds():
    [clip] = import_file(AMC_WALK)
    long_clip = type(clip)(qpos=np.concatenate([clip.qpos] * 3), info=clip.info, dt_s=clip.dt_s)  # 10.3 s
    snippets = cut_snippets(long_clip)
    assert len(snippets) == 2
    assert all(2.0 <= s.duration_s <= 6.0 for s in snippets)
    assert sum(s.num_frames for s in snippets) == long_clip.num_frames
    assert [s.info.start_frame for s in snippets] == [0, snippets[0].num_frames]
    assert all(s.info.parent == clip.name for s in snippets)
    np.testing.assert_array_equal(snippets[1].qpos[0], long_clip.qpos[snippets[0].num_frames])
    assert cut_snippets(clip) == [clip]  # 3.4 s stays whole


def test_mirror_swaps_sides_and_reflects_the_world():
    body = load_humanoid()
    [clip] = import_file(AMC_WALK)
    mirrored = mirrored_copy(clip)
    assert mirrored.info.mirrored and mirrored.name.endswith("_mirror")
    legs = [n for n in body.tracking_body_names if n[1:] in ("femur", "tibia", "foot", "toes")]
    original = body_positions(body, clip.qpos, body.body_ids(legs))
    swapped = body_positions(body, mirrored.qpos, body.body_ids([_swap_side(n) for n in legs]))
    np.testing.assert_allclose(original @ WORLD_REFLECTION, swapped, atol=1e-6)
    twice = mirrored_copy(mirrored)
    np.testing.assert_allclose(twice.qpos[:, :3], clip.qpos[:, :3], atol=1e-9)
    legs_joints = [k for k, n in enumerate(body.joint_names) if n[1:].startswith(("femur", "tibia", "foot", "toes"))]
    np.testing.assert_allclose(twice.qpos[:, 7:][:, legs_joints], clip.qpos[:, 7:][:, legs_joints], atol=1e-9)


def test_splits_are_deterministic_stratified_and_keep_snippets_together():
    [clip] = import_file(AMC_WALK)
    clips = []
    for k in range(20):
        for piece in range(2):
            clips.append(clip.with_info(name=f"walk{k}_s{piece}", source=f"walk{k}.bvh", category="walk"))
    for k in range(10):
        clips.append(clip.with_info(name=f"jump{k}", source=f"jump{k}.bvh", category="jump"))
    first, second = assign_splits(clips), assign_splits(list(reversed(clips)))
    split_of = {c.name: c.info.split for c in first}
    assert split_of == {c.name: c.info.split for c in second}
    held_walks = {c.info.source for c in first if c.info.split == "held_out" and c.info.category == "walk"}
    held_jumps = {c.info.source for c in first if c.info.split == "held_out" and c.info.category == "jump"}
    assert len(held_walks) == 2 and len(held_jumps) == 1
    for c in first:  # both snippets of a source share its split
        if c.info.category == "walk":
            assert c.info.split == split_of[c.name.split("_s")[0] + "_s0"]


def test_categories_from_descriptions():
    assert categorise("walk on uneven terrain") == "walk"
    assert categorise("run/jog") == "run"
    assert categorise("playground - forward jumps, turn around") == "jump"
    assert categorise("backflip") == "acrobatics"
    assert categorise("wash self") == "other"


def test_mocap_keypoints_travel_with_clips_snippets_and_the_library(tmp_path):
    from npmp_studio.clips.keypoints import KEYPOINT_NAMES
    from npmp_studio.clips.library import ClipLibrary, write_library
    from npmp_studio.clips.retarget import keypoint_errors_cm

    [clip] = import_file(DEEPMIMIC_DIR / "humanoid3d_walk.txt")
    assert clip.mocap_keypoints_m.shape == (clip.num_frames, len(KEYPOINT_NAMES), 3)
    errors = keypoint_errors_cm(load_humanoid(), clip.qpos, clip.mocap_keypoints_m)
    assert np.nanmean(errors) == pytest.approx(clip.info.report.mean_keypoint_error_cm, abs=1e-3)
    write_library(tmp_path / "lib.h5", [clip])
    stored = ClipLibrary(tmp_path / "lib.h5").load(clip.name)
    np.testing.assert_allclose(stored.mocap_keypoints_m, clip.mocap_keypoints_m, atol=1e-6)
    mirrored = mirrored_copy(clip)
    mirror_errors = keypoint_errors_cm(load_humanoid(), mirrored.qpos, mirrored.mocap_keypoints_m)
    assert np.nanmean(mirror_errors) < np.nanmean(errors) + 1.0  # the mirror image fits its mirrored mocap
