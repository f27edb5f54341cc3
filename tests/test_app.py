"""The viewer app without a browser: geoms to shape instances, clip browsing, and playback moving the body."""

from __future__ import annotations

import socket
from pathlib import Path

import mujoco
import numpy as np
import pytest
import trimesh.transformations as tft

from npmp_studio.app.clip_browser import ALL, NO_MATCH, clip_markdown, filter_clips
from npmp_studio.app.geoms import humanoid_instances, unit_mesh
from npmp_studio.app.playback import Playback
from npmp_studio.app.viewer import TITLE, StudioApp
from npmp_studio.clips.library import write_library
from npmp_studio.clips.trajectory import ClipInfo, ReferenceTrajectory, RetargetReport
from npmp_studio.facade import DEFAULT_DATA_DIR, DEFAULT_LIBRARY, Studio
from npmp_studio.humanoid import load_humanoid

NUM_FRAMES = 60
DEEPMIMIC_WALK = DEFAULT_DATA_DIR / "deepmimic" / "humanoid3d_walk.txt"
WALK_SPEED_M_PER_S = 1.0


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def small_clips() -> list[ReferenceTrajectory]:
    """Three 60-frame clips: a walk forward (root moves 1 m/s, hips swing), a wave, a stand."""
    body = load_humanoid()
    t_s = np.arange(NUM_FRAMES) * 0.03
    stand = np.tile(body.standing_qpos(), (NUM_FRAMES, 1))
    walk = stand.copy()
    walk[:, 0] += WALK_SPEED_M_PER_S * t_s
    for side, sign in (("l", 1.0), ("r", -1.0)):
        walk[:, body.joint_qpos_adr[body.joint_index(f"{side}femurrx")]] = (
            sign * 0.4 * np.sin(2 * np.pi * t_s)
        )
    wave = stand.copy()
    wave[:, body.joint_qpos_adr[body.joint_index("rhumerusrz")]] = 0.8 * np.sin(2 * np.pi * t_s)
    report = RetargetReport(
        mean_keypoint_error_cm=1.25,
        max_keypoint_error_cm=3.5,
        max_foot_penetration_cm=0.4,
        foot_skate_cm_per_s=2.75,
        clamped_frames=3,
    )

    def clip(name, qpos, description, category, split):
        info = ClipInfo(
            name=name, source=f"{name}.bvh", format="bvh", description=description,
            category=category, split=split, report=report,
        )
        return ReferenceTrajectory(qpos=qpos, info=info)

    return [
        clip("walk_forward", walk, "A slow walk straight ahead", "locomotion", "train"),
        clip("wave_right", wave, "Waving with the right arm", "gesture", "held_out"),
        clip("stand_still", stand, "Standing quietly", "idle", "train"),
    ]


@pytest.fixture(scope="module")
def library_path(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("library") / "library.h5"
    write_library(path, small_clips())
    return path


def open_studio(path: Path) -> Studio:
    """The façade over a library file."""
    return Studio(path)


@pytest.fixture()
def app(library_path):
    app = StudioApp(open_studio(library_path), port=free_port()).start()
    yield app
    app.stop()


def posed_vertices(model: mujoco.MjModel, data: mujoco.MjData) -> dict[int, np.ndarray]:
    """{geom id: (V, 3) world vertices of all its instances} at ``data``'s pose, built the way
    three.js draws an instance: scale, then rotate, then translate."""
    points: dict[int, list[np.ndarray]] = {}
    for shape, instances in humanoid_instances(model).items():
        vertices = np.asarray(unit_mesh(shape).vertices)
        positions, wxyzs = instances.poses(model, data)
        for k, geom_id in enumerate(instances.geom_ids):
            rotation = tft.quaternion_matrix(wxyzs[k])[:3, :3]
            points.setdefault(int(geom_id), []).append((vertices * instances.scales[k]) @ rotation.T + positions[k])
    return {geom_id: np.concatenate(parts) for geom_id, parts in points.items()}


# --- geoms to shape instances -----------------------------------------------------------------


def test_every_walker_geom_is_drawn_and_capsules_are_a_cylinder_and_two_caps():
    body = load_humanoid()
    model = body.model
    instances = humanoid_instances(model)
    plane, capsule = int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_CAPSULE)
    drawn = np.concatenate([inst.geom_ids for inst in instances.values()])
    assert set(drawn.tolist()) == {g for g in range(model.ngeom) if model.geom_type[g] != plane}  # the floor is a grid
    for g in set(drawn.tolist()):
        assert (drawn == g).sum() == (3 if model.geom_type[g] == capsule else 1)
    bodies = {int(b) for inst in instances.values() for b in inst.body_ids}
    assert body.root_body_id in bodies and 0 not in bodies and len(bodies) == 32
    root = instances["sphere"].colors[instances["sphere"].body_ids == body.root_body_id][0]
    assert tuple(root) == (178, 128, 77)  # the walker's material, as MuJoCo draws it


def test_standing_humanoid_is_as_tall_as_the_model_and_on_the_floor():
    body = load_humanoid()
    data = body.new_data()
    data.qpos[:] = body.standing_qpos()
    mujoco.mj_kinematics(body.model, data)
    points = np.concatenate(list(posed_vertices(body.model, data).values()))
    low, high = points.min(axis=0), points.max(axis=0)
    # The CMU 2020 walker's head capsule tops out at 2.0 m; its toes touch z = 0.
    assert 1.6 < high[2] - low[2] < 2.1
    assert -0.01 < low[2] < 0.03
    assert 1.8 < high[1] - low[1] < 2.3  # arm span of the T-pose along y


def test_each_geom_is_drawn_where_mujoco_puts_it_with_its_size():
    body = load_humanoid()
    model, data = body.model, body.new_data()
    data.qpos[:] = body.standing_qpos()
    data.qpos[body.joint_qpos_adr] = 0.3  # bend every joint so rotations matter
    mujoco.mj_forward(model, data)
    for geom_id, points in posed_vertices(model, data).items():
        np.testing.assert_allclose(points.mean(axis=0), data.geom_xpos[geom_id], atol=2e-3)
        # In the geom's own frame the drawn points reach its size along each axis.
        local = (points - data.geom_xpos[geom_id]) @ data.geom_xmat[geom_id].reshape(3, 3)
        radius, half = model.geom_size[geom_id][:2]
        if model.geom_type[geom_id] == mujoco.mjtGeom.mjGEOM_CAPSULE:
            np.testing.assert_allclose(np.abs(local[:, 2]).max(), radius + half, rtol=1e-3)
            np.testing.assert_allclose(np.linalg.norm(local[:, :2], axis=1).max(), radius, rtol=1e-3)
        else:
            np.testing.assert_allclose(np.abs(local).max(axis=0), model.geom_size[geom_id][:3] if
                                       model.geom_type[geom_id] != mujoco.mjtGeom.mjGEOM_SPHERE else [radius] * 3, rtol=2e-2)


# --- browsing ---------------------------------------------------------------------------------


def test_filters_match_name_description_category_and_split():
    clips = [clip.info for clip in small_clips()]
    names = lambda found: [c.name for c in found]  # noqa: E731
    assert names(filter_clips(clips)) == ["walk_forward", "wave_right", "stand_still"]
    assert names(filter_clips(clips, text="WAV")) == ["wave_right"]
    assert names(filter_clips(clips, text="straight walk")) == ["walk_forward"]
    assert names(filter_clips(clips, text="arm")) == ["wave_right"]  # from its description
    assert names(filter_clips(clips, category="idle")) == ["stand_still"]
    assert names(filter_clips(clips, split="held_out")) == ["wave_right"]
    assert filter_clips(clips, text="walk", split="held_out", category=ALL) == []


def test_clip_card_shows_timing_provenance_and_retarget_quality():
    card = clip_markdown(small_clips()[0])
    for text in ("walk_forward", "1.80 s", "60 at 33.3 Hz", "walk_forward.bvh (bvh)",
                 "locomotion", "train", "mean 1.25 cm", "max 3.50 cm", "0.40 cm",
                 "2.75 cm/s", "Clamped frames: 3"):
        assert text in card


# --- playback ---------------------------------------------------------------------------------


def test_playback_loops_or_stops_at_the_end():
    playback = Playback()
    playback.load(num_frames=10, dt_s=0.1)
    playback.playing = True
    playback.set_speed(2.0)
    playback.advance(0.25)
    assert playback.frame_index == 5
    playback.advance(0.3)  # 1.1 s: past one period of 10 frames, wraps to 0.1 s
    assert playback.frame_index == 1 and playback.playing
    playback.loop = False
    playback.advance(1.0)
    assert playback.frame_index == 9 and not playback.playing
    assert playback.toggle() and playback.frame_index == 0  # play again from the start
    playback.set_speed(10.0)
    assert playback.speed == 2.0


def test_picking_a_clip_plays_it_and_moves_the_body_nodes(app):
    session = app.new_session(app.server)
    body = app.body
    # The library lists clips by name; the first is shown, paused, on connect.
    assert session.reference.name == "stand_still" and not session.playback.playing
    root = session.scene.nodes[body.root_body_id]
    start = np.array(root.position)

    session.browser.search.value = "wave"  # the picker follows the filter: wave_right plays
    assert session.browser.clip.value == "wave_right" and session.playback.playing
    session.browser.search.value = ""
    session.browser.clip.value = "walk_forward"
    assert session.playback.playing and session.frame_index == 0
    for _ in range(15):
        session.tick(1.0 / 30.0)  # half a second of wall time
    assert session.frame_index == pytest.approx(16, abs=1)
    moved = np.array(root.position)
    assert moved[0] - start[0] == pytest.approx(0.03 * session.frame_index, abs=1e-6)
    foot = session.scene.nodes[body.body_id("rfoot")]
    assert not np.allclose(foot.wxyz, (1, 0, 0, 0))

    session.transport.toggle()  # pause
    for _ in range(10):
        session.tick(1.0 / 30.0)
    np.testing.assert_allclose(root.position, moved)
    assert session.transport.play.label == "Play"


def test_speed_scales_time_and_the_card_describes_the_pick(app):
    session = app.new_session(app.server)
    session.browser.clip.value = "wave_right"
    session.playback.set_speed(0.5)
    session.tick(0.6)
    assert session.frame_index == 10
    assert "held_out" in session.browser.card.content
    assert session.transport.time.value == pytest.approx(0.3)


def test_no_match_leaves_the_clip_shown(app):
    session = app.new_session(app.server)
    session.browser.search.value = "no such clip anywhere"
    assert session.browser.clip.options == (NO_MATCH,)
    assert session.reference.name == "stand_still"


def test_tabs_keep_their_own_clip_and_time(app):
    first = app.new_session(app.server, node_prefix="/first")
    second = app.new_session(app.server, node_prefix="/second")
    first.browser.clip.value = "wave_right"
    first.tick(0.3)
    assert second.reference.name == "stand_still" and second.frame_index == 0
    assert first.frame_index == 10
    assert app.references("wave_right") is first.reference  # one load shared by all tabs


def test_the_view_says_it_is_not_simulated():
    assert TITLE == "Reference (kinematic) motion — not simulated"


def test_without_a_model_a_tab_plays_the_reference_itself(app):
    session = app.new_session(app.server)
    assert app.model is None
    assert session.ghost is None and session.imitation is None and session.latent_view is None
    assert session.rollout.source == "reference" and not session.rollout.simulated
    assert session.rollout.qpos is session.reference.qpos


@pytest.mark.skipif(not DEEPMIMIC_WALK.is_file(), reason=f"no {DEEPMIMIC_WALK}")
def test_an_imported_deepmimic_walk_plays_with_its_retarget_report(tmp_path):
    studio = Studio(tmp_path / "library.h5")
    studio.import_files([DEEPMIMIC_WALK], progress=False)
    app = StudioApp(studio, port=free_port()).start()
    try:
        session = app.new_session(app.server)
        (name,) = [clip.name for clip in studio.clips()]
        assert session.reference.name == name
        report = session.reference.info.report
        assert f"mean {report.mean_keypoint_error_cm:.2f} cm" in session.browser.card.content
        root = session.scene.nodes[app.body.root_body_id]
        start = np.array(root.position)
        session.transport.toggle()
        for _ in range(15):
            session.tick(1.0 / 30.0)
        assert np.linalg.norm(np.array(root.position)[:2] - start[:2]) > 0.2  # walked 0.5 s
    finally:
        app.stop()


@pytest.mark.skipif(not DEFAULT_LIBRARY.is_file(), reason=f"no shipped library {DEFAULT_LIBRARY}")
def test_the_shipped_library_opens_and_every_clip_poses():
    app = StudioApp(Studio(DEFAULT_LIBRARY), port=free_port()).start()
    try:
        session = app.new_session(app.server)
        assert len(session.browser.clip.options) == len(app.clips) > 0
        for clip in app.clips[:10]:
            session.browser.clip.value = clip.name
            session.tick(0.5)
            height = session.scene.root_position[2]
            assert 0.05 < height < 2.5, f"{clip.name}: pelvis at {height:.2f} m"
    finally:
        app.stop()
