"""A tab's tools on real, small data: upload a BVH or AMC cut to a few frames and watch the NPMP
imitate it; export the rollout as .npz and as a video; show a clip's expert simulated in
physics; colour the humanoid by its tracking error. Without a browser (the tab is the server);
``test_app_tools_browser.py`` drives the same through headless Chromium.
"""

from __future__ import annotations

import io
import os
import shutil

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import mujoco
import numpy as np
import pytest

from conftest import AMC_WALK, BVH_DIR, require_data
from npmp_studio.analysis.body_error import (
    ErrorColourScale,
    body_position_errors_cm,
    error_colours,
    error_levels,
)
from npmp_studio.app.export import export_name, rollout_arrays, rollout_npz
from npmp_studio.app.expert_view import EXPERT_OFFSET_M
from npmp_studio.app.rollout import ONE_SHOT, SPLICE, Rollout
from npmp_studio.app.video import VideoConfig, frame_indices, render_video
from npmp_studio.clips.upload import (
    UPLOAD_PREFIX,
    UPLOAD_SPLIT,
    UploadConfig,
    cut_bvh_text,
    import_upload,
    safe_file_name,
)
from npmp_studio.errors import ClipImportError, MalformedFileError, UnknownFormatError
from npmp_studio.humanoid import load_humanoid

BVH_SOURCE = BVH_DIR / "002_03.bvh"
BVH_FRAMES = 40
"""0.67 s at 60 fps: 22 control frames, enough for the NPMP (7) and a few seconds of preparation."""
AMC_FRAMES = 60
"""0.5 s at 120 fps: 17 control frames."""
WALK = "deepmimic_walk"
"""A shipped clip with a working expert (37 steps)."""


def short_bvh_bytes(frames: int = BVH_FRAMES) -> bytes:
    """002_03.bvh (a CMU walk on the Character-Creator rig) cut to its first ``frames`` frames."""
    require_data()
    lines = BVH_SOURCE.read_text().splitlines()
    at = next(k for k, line in enumerate(lines) if line.startswith("Frames:"))
    kept = lines[:at] + [f"Frames: {frames}", lines[at + 1]] + lines[at + 2 : at + 2 + frames]
    return ("\n".join(kept) + "\n").encode()


def short_amc_bytes(frames: int = AMC_FRAMES) -> bytes:
    """walk_1.amc (CMU skeleton) up to its frame ``frames``."""
    require_data()
    out = []
    for line in AMC_WALK.read_text().splitlines():
        if line.strip().isdigit() and int(line) > frames:
            break
        out.append(line)
    return ("\n".join(out) + "\n").encode()


# --- uploads: parsed safely, errors that name the file ------------------------------------------


def test_an_uploaded_bvh_is_retargeted_cut_and_named_as_an_upload():
    data = short_bvh_bytes(86)  # 1.43 s in the file
    clip = import_upload("C:\\Users\\me\\002_03.bvh", data, UploadConfig(max_duration_s=0.7))
    assert clip.name == UPLOAD_PREFIX + "002_03" and clip.info.source == "002_03.bvh"
    assert clip.info.split == UPLOAD_SPLIT and clip.info.format == "bvh"
    assert clip.num_frames == 24  # 43 source frames (0.7 s) at 60 fps -> 24 frames at 33 Hz
    report = clip.info.report
    assert report.notes["cut_to_frames"].startswith("43 of 86")
    assert report.mean_keypoint_error_cm < 3.0  # the retarget report comes along
    assert np.all(np.isfinite(clip.qpos)) and clip.qpos.shape[1] == 63


def test_an_uploaded_amc_is_read_on_the_cmu_skeleton():
    clip = import_upload("walk_1.amc", short_amc_bytes())
    assert clip.name == "upload_walk_1" and clip.info.format == "amc" and clip.num_frames == 17
    assert clip.info.report.mean_keypoint_error_cm < 3.0


@pytest.mark.parametrize(
    ("name", "content", "error", "message"),
    [
        ("skeleton.asf", b":version 1.10", ClipImportError, "skeleton.asf: an ASF skeleton is not needed"),
        ("notes.txt", b"hello", UnknownFormatError, "notes.txt: unsupported file type .txt"),
        ("empty.bvh", b"  \n", MalformedFileError, "empty.bvh: the file is empty"),
        ("image.bvh", b"\x89PNG\r\n\x1a\n\x00\x00", MalformedFileError, "image.bvh: binary data"),
        ("walk.bvh", b"root 1 2 3\n", MalformedFileError, "walk.bvh: named .bvh but its content is not BVH"),
        ("../../etc/passwd.bvh", b"HIERARCHY\nROOT", MalformedFileError, "passwd.bvh:"),
    ],
)
def test_a_bad_upload_fails_with_the_file_and_the_problem(name, content, error, message):
    with pytest.raises(error) as raised:
        import_upload(name, content)
    assert str(raised.value).startswith(message)
    assert "/tmp" not in str(raised.value)  # the user's name, not where it was staged


def test_uploads_over_the_size_limit_and_amc_of_another_skeleton_are_refused():
    data = short_bvh_bytes()
    with pytest.raises(ClipImportError, match=rf"big\.bvh: {len(data) // 1024} KB is over the upload limit of 20 KB"):
        import_upload("big.bvh", data, UploadConfig(max_bytes=20 * 1024))
    with pytest.raises(ClipImportError, match=r"huge\.bvh: 20\.5 MB is over the upload limit of 20\.0 MB"):
        import_upload("huge.bvh", b"H" * (20 * 1024 * 1024 + 512 * 1024))
    other = short_amc_bytes().replace(b"rtibia", b"rshin")
    with pytest.raises(MalformedFileError, match=r"other\.amc: frame 1 does not list the CMU skeleton's bones"):
        import_upload("other.amc", other)


def test_file_names_are_reduced_to_a_safe_base_name():
    assert safe_file_name("../../x y/évil;rm -rf.bvh") == "vil_rm_-rf.bvh"
    assert safe_file_name("C:\\a\\b.amc") == "b.amc" and safe_file_name("...") == "upload"
    text, declared, kept = cut_bvh_text(short_bvh_bytes(20).decode(), 0.1)
    assert (declared, kept) == (20, 7) and "Frames: 7" in text


# --- per-body tracking error, in colour ---------------------------------------------------------


def test_body_errors_come_from_forward_kinematics_of_the_two_poses():
    body = load_humanoid()
    standing = body.standing_qpos()
    assert np.allclose(body_position_errors_cm(body.model, standing, standing), 0.0)
    shifted = standing.copy()
    shifted[0] += 0.10  # the whole body 10 cm along x
    errors = body_position_errors_cm(body.model, shifted, standing, np.arange(1, body.model.nbody))
    np.testing.assert_allclose(errors, 10.0, atol=1e-9)
    bent = standing.copy()
    bent[body.joint_qpos_adr[body.joint_index("rtibiarx")]] = 1.0  # bend the right knee
    errors = body_position_errors_cm(body.model, bent, standing)
    foot, thigh, left_foot = (body.body_id(name) for name in ("rfoot", "rfemur", "lfoot"))
    assert errors[foot] > 20.0 and errors[thigh] == 0.0 and errors[left_foot] == 0.0


def test_error_colours_run_from_green_under_5_cm_to_red_from_30_cm():
    scale = ErrorColourScale()
    colours = error_colours(np.array([0.0, 4.9, 17.5, 30.0, 80.0]), scale)
    assert tuple(colours[0]) == scale.good_rgb == tuple(colours[1])
    assert tuple(colours[2]) == scale.middle_rgb
    assert tuple(colours[3]) == scale.bad_rgb == tuple(colours[4])
    levels = error_levels(np.array([5.0, 6.0, 7.1, 29.0]), scale)
    assert levels[0] == 0 and levels[1] == levels[0] and levels[2] == 1 and levels[3] == scale.levels
    with pytest.raises(ValueError, match="must exceed"):
        error_levels(np.zeros(1), ErrorColourScale(good_cm=10.0, bad_cm=5.0))


# --- export ---------------------------------------------------------------------------------------


def small_rollout(steps: int = 6) -> Rollout:
    body = load_humanoid()
    qpos = np.tile(body.standing_qpos(), (steps + 1, 1))
    qpos[:, 0] = np.linspace(0.0, 0.3, steps + 1)
    return Rollout(name="a clip:0-5 + b", source=SPLICE, qpos=qpos, dt_s=0.03, ghost=qpos + 0.01,
                   rewards=np.full(steps, 0.5), latents=np.ones((steps, 4)), survived_steps=steps, total_steps=steps)


def test_the_npz_export_holds_the_rollout_and_loads_without_pickle():
    rollout = small_rollout()
    data = np.load(io.BytesIO(rollout_npz(rollout, model_id="abc:14000")), allow_pickle=False)
    np.testing.assert_array_equal(data["qpos"], rollout.qpos)
    np.testing.assert_array_equal(data["reference_qpos"], rollout.ghost)
    np.testing.assert_array_equal(data["rewards"], rollout.rewards)
    np.testing.assert_array_equal(data["latents"], rollout.latents)
    assert str(data["clip"]) == rollout.name and str(data["model_id"]) == "abc:14000"
    assert float(data["dt_s"]) == 0.03 and int(data["survived_steps"]) == 6
    assert "relative_return" not in rollout_arrays(rollout)  # a splice has none
    assert export_name(rollout, "mp4") == "a_clip_0-5_+_b_splice.mp4"


def test_frames_are_capped_evenly_and_a_gif_is_rendered_offscreen():
    assert list(frame_indices(5, 10)) == [0, 1, 2, 3, 4]
    assert list(frame_indices(100, 4)) == [0, 33, 66, 99]
    rollout = small_rollout()
    seen = []
    data = render_video(rollout.qpos, rollout.ghost, rollout.dt_s, "gif",
                        VideoConfig(width=96, height=64, max_frames=4), progress=lambda i, n: seen.append((i, n)))
    import imageio.v3 as iio

    frames = iio.imread(data, extension=".gif")
    assert frames.shape[:3] == (4, 64, 96)  # 7 frames capped to 4
    assert seen[-1] == (4, 4)
    assert frames[..., :3].std() > 5.0  # a picture, not a blank buffer


# --- the app: a tab imports, exports, shows the expert and the colours --------------------------


def summary_with_spin_not_working(folder):
    """The shipped experts' records with the spin's marked not working (as the stage marks a
    clip whose MPC fell): the app must then offer no expert for it, its nominal file
    notwithstanding."""
    import json

    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY

    records = json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())
    for record in records:
        if record["clip"] == "deepmimic_dance_spin":
            record["working"] = False
    path = folder / "experts.json"
    path.write_text(json.dumps(records))
    return path


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from test_app_model import open_model_app, write_small_library

    from npmp_studio.facade import DEFAULT_MODEL, DEFAULT_REFERENCES

    if not (DEFAULT_MODEL.is_file() and DEFAULT_REFERENCES.is_file()):
        pytest.skip(f"needs the model {DEFAULT_MODEL} and the references {DEFAULT_REFERENCES}")
    folder = tmp_path_factory.mktemp("tools")
    app = open_model_app(write_small_library(folder / "small.h5"), summary_with_spin_not_working(folder)).start()
    yield app
    app.stop()


def wait_import(session, timeout_s: float = 120.0) -> None:
    import time

    deadline = time.monotonic() + timeout_s
    while session.tools._importing is not None:
        assert time.monotonic() < deadline, "the import took too long"
        time.sleep(0.1)
    assert session.wait(60.0)


def test_an_upload_joins_the_tab_and_the_npmp_imitates_it_as_a_library_clip(app):
    from npmp_studio.analysis.imported import one_shot_reference, prepare_reference

    session = app.new_session(app.server, node_prefix="/upload")
    assert session.wait(60.0)
    data = short_bvh_bytes()
    session.tools.upload("002_03.bvh", data)
    wait_import(session)
    name = "upload_002_03"
    assert session.last_error is None
    assert session.rollout.name == name and session.rollout.source == ONE_SHOT and session.playback.playing
    assert name in session.browser.clip.options and session.browser.clip.value == name
    assert name not in app.model.clips  # this tab's only: the shared library is unchanged
    report = session.tools.import_panel.report.content
    assert "Retarget quality" in report and "Physical consistency" in report
    # The same preparation and one-shot imitation as a library clip, deterministically.
    ready = prepare_reference(import_upload("002_03.bvh", data))
    latents, run = one_shot_reference(app.model.session.model, ready)
    np.testing.assert_allclose(session.rollout.qpos, run.qpos, atol=1e-9)
    np.testing.assert_allclose(session.rollout.ghost, ready.qpos[: run.clip_steps + 1])
    # Picking it again replays it without a new import; other clips still play.
    session.browser.clip.value = WALK
    assert session.wait(60.0) and session.rollout.name == WALK
    session.browser.clip.value = name
    assert session.wait(60.0) and session.rollout is session.tools.imported[name].rollout

    session.tools.upload("broken.amc", b"1\nroot 0 0 0 0 0 0\n")
    wait_import(session)
    assert session.last_error.startswith("Import failed: broken.amc: frame 1 does not list")
    assert "Import failed" in session.tools.import_panel.status.content
    assert session.rollout.name == name  # the tab goes on playing


def test_the_rollout_on_screen_exports_as_npz_and_mp4(app):
    session = app.new_session(app.server, node_prefix="/export")
    session.pick(WALK)
    assert session.wait(60.0)
    session.tools.export_data()
    name, data = session.tools.last_download
    arrays = np.load(io.BytesIO(data), allow_pickle=False)
    assert name == f"{WALK}_{ONE_SHOT}.npz" and str(arrays["clip"]) == WALK
    np.testing.assert_array_equal(arrays["qpos"], session.rollout.qpos)
    assert str(arrays["model_id"]) == app.model.session.model_id

    session.tools.config = dataclass_replace(session.tools.config, mp4=VideoConfig(width=160, height=120, max_frames=8))
    session.tools.export_video("mp4")
    assert session.tools.wait(120.0)
    name, data = session.tools.last_download
    import imageio.v3 as iio

    frames = iio.imread(data, extension=".mp4")
    assert name == f"{WALK}_{ONE_SHOT}.mp4" and frames.shape[:3] == (8, 120, 160)
    assert "Sent" in session.tools.export_panel.status.content


def dataclass_replace(config, **changes):
    import dataclasses

    return dataclasses.replace(config, **changes)


def test_the_expert_runs_in_physics_beside_the_npmp_and_colours_follow_the_error(app):
    from npmp_studio.analysis.expert_rollout import find_expert, simulate_expert

    session = app.new_session(app.server, node_prefix="/expert")
    session.pick(WALK)
    assert session.wait(60.0)
    tools, root = session.tools, app.body.root_body_id
    assert not tools.expert.checkbox.disabled  # the walk has an expert
    tools.expert.checkbox.value = True
    assert session.wait(60.0)
    import time

    deadline = time.monotonic() + 60.0
    while tools.expert.run is None:
        assert time.monotonic() < deadline, "the expert's run did not arrive"
        time.sleep(0.05)
    run = tools.expert.run
    assert run.clip == WALK and run.survived_steps == run.total_steps
    reference = app.model.reference(WALK)
    # Simulated, not replayed: physics differs from the reference, and equals a direct run.
    assert not np.allclose(run.qpos[10], reference.qpos[10], atol=1e-3)
    expert, source = find_expert(WALK, work_dir=tools.config.experts_work_dir, nominal_dir=tools.config.nominal_dir)
    np.testing.assert_allclose(run.qpos, simulate_expert(reference, expert).qpos, atol=1e-9)

    session.transport.toggle()
    session.playback.seek(12 * reference.dt_s)
    session.tick(0.0)
    assert tools.expert.body.nodes[root].visible
    data = mujoco.MjData(app.body.model)
    data.qpos[:] = run.qpos[12]
    mujoco.mj_kinematics(app.body.model, data)
    np.testing.assert_allclose(tools.expert.body.nodes[root].position, data.xpos[root] + EXPERT_OFFSET_M, atol=1e-5)

    own = tuple(session.scene.nodes[root].color)
    tools.colour.value = True  # colour by tracking error at this frame
    rollout = session.rollout
    errors = body_position_errors_cm(app.body.model, rollout.body_qpos(12), rollout.ghost_qpos(12), session.scene.body_ids)
    expected = error_colours(errors)
    for k, body_id in enumerate(session.scene.body_ids):
        assert tuple(session.scene.nodes[body_id].color) == tuple(int(c) for c in expected[k])
    assert "worst body now" in tools.legend.content
    tools.colour.value = False
    assert tuple(session.scene.nodes[root].color) == own

    session.pick("deepmimic_dance_spin")  # its record not working here: no expert, its nominal notwithstanding
    assert session.wait(60.0)
    assert tools.expert.checkbox.disabled and not tools.expert.body.nodes[root].visible


def test_a_clip_without_gains_in_the_work_folder_fits_them_along_the_shipped_nominal(tmp_path):
    from npmp_studio.analysis.expert_rollout import find_expert, has_expert, simulate_expert
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES

    nominals = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
    if not (nominals / f"{WALK}.npz").is_file():
        pytest.skip("needs the shipped expert nominals")
    # A nominal folder holding the walk's alone (every library clip has a shipped nominal now).
    shipped, nominals = nominals, tmp_path / "nominals"
    nominals.mkdir()
    shutil.copyfile(shipped / f"{WALK}.npz", nominals / f"{WALK}.npz")
    assert has_expert(WALK, work_dir=tmp_path, nominal_dir=nominals)
    assert not has_expert("deepmimic_dance_spin", work_dir=tmp_path, nominal_dir=nominals)
    expert, source = find_expert(WALK, work_dir=tmp_path, nominal_dir=nominals)
    assert source.startswith("fitted along the nominal")  # with the nominal's own weights where it carries them
    run = simulate_expert(ClipLibrary(DEFAULT_REFERENCES).load(WALK), expert, gains_source=source)
    assert run.survived_steps == run.total_steps == 37 and float(np.mean(run.rewards)) > 0.6
    # The fit is kept: the second time the gains come from the cache, the same law.
    cached, again = find_expert(WALK, work_dir=tmp_path, nominal_dir=nominals)
    assert again == f"{source} (cached)"
    np.testing.assert_array_equal(cached.policy.gains, expert.policy.gains)
    fitted = source
    # A cache fitted on another nominal (or broken) is not used: fitted again.
    cache = tmp_path / "fitted_gains" / f"{WALK}.npz"
    np.savez(cache, gains=np.zeros_like(expert.policy.gains, dtype=np.float32), nominal_sha1=np.array("0" * 40))
    refitted, source = find_expert(WALK, work_dir=tmp_path, nominal_dir=nominals)
    assert source == fitted
    np.testing.assert_array_equal(refitted.policy.gains, expert.policy.gains)
    cache.write_bytes(b"not an npz")
    assert find_expert(WALK, work_dir=tmp_path, nominal_dir=nominals)[1] == fitted
    with pytest.raises(FileNotFoundError, match="has no expert"):
        find_expert("deepmimic_dance_spin", work_dir=tmp_path, nominal_dir=nominals)


def test_background_work_waits_for_a_quiet_period_after_the_last_poke():
    import threading
    import time

    from npmp_studio.app.startup import DeferredStart

    started = threading.Event()
    deferred = DeferredStart(started.set, quiet_s=0.3)
    deferred.poke()
    time.sleep(0.2)
    deferred.poke()  # a tab connected: another 0.3 s
    time.sleep(0.2)
    assert not started.is_set()
    assert started.wait(1.0) and deferred.started
    cancelled = DeferredStart(lambda: pytest.fail("started after cancel"), quiet_s=0.05)
    cancelled.poke()
    cancelled.cancel()
    time.sleep(0.15)
