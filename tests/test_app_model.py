"""The app with the trained model, without a browser: a tab plays the humanoid simulated by the
NPMP beside its reference ghost, scores it, maps its latents, optimises and splices them.

Real data, no mocks: the model at models/npmp.pt and three short clips of the shipped
references (a walk, a jog and a dance spin of 28 to 43 frames), so every simulation is short.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import mujoco
import numpy as np
import pytest
import torch

from npmp_studio.analysis.optimise import OptimiseConfig, run_summary
from npmp_studio.analysis.session import LatentSession
from npmp_studio.app.imitation_panel import FAILED_MARK, rollout_markdown
from npmp_studio.app.rollout import FAILED_RELATIVE_RETURN, ONE_SHOT, OPTIMISED, SPLICE, Rollout
from npmp_studio.app.viewer import DEFAULT_NOMINAL_DIR, MODEL_TITLE, TITLE, StudioApp, build_app
from npmp_studio.clips.library import ClipLibrary, write_library
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_LIBRARY, DEFAULT_MODEL, DEFAULT_REFERENCES, Studio

from test_app import free_port

torch.set_num_threads(1)

WALK, JOG, SPIN = "deepmimic_walk", "deepmimic_jog", "deepmimic_dance_spin"
SMALL_CLIPS = (WALK, JOG, SPIN)
"""Short clips: WALK and JOG have working experts (a relative return); so has SPIN since the
twelfth round of experts (tests that need a clip without one mark SPIN's record not working)."""
JOB_TIMEOUT_S = 300.0  # an optimisation: relabelling rounds and the search in physics, on a slow or busy machine

pytestmark = pytest.mark.skipif(
    not (DEFAULT_MODEL.is_file() and DEFAULT_REFERENCES.is_file()),
    reason=f"needs the model {DEFAULT_MODEL} and the references {DEFAULT_REFERENCES}",
)


def write_small_library(path: Path) -> Path:
    """The three short clips of the shipped references, as their own library file."""
    references = ClipLibrary(DEFAULT_REFERENCES)
    write_library(path, [references.load(name) for name in SMALL_CLIPS])
    return path


QUICK_OPTIMISE = OptimiseConfig(relabel_rounds=1, search_rounds=2, wide_search_rounds=0)
"""The Optimise button with fewer rounds (``app.py --relabel-rounds 1 --search-rounds 2
--wide-search-rounds 0``): these tests check the app's side (a worker, the before/after table,
the optimised run played); what the default optimisation reaches is test_analysis's and
docs/RESULTS.md's. The default took 70 s here and 300 s in the browser test on a slow machine."""


def open_model_app(library: Path, experts_json: Path = DEFAULT_EXPERTS_SUMMARY) -> StudioApp:
    session = LatentSession(DEFAULT_MODEL, library, experts_json, DEFAULT_NOMINAL_DIR)
    return StudioApp(Studio(library), model=session, port=free_port(), optimise_config=QUICK_OPTIMISE)


@pytest.fixture(scope="module")
def small_library(tmp_path_factory) -> Path:
    return write_small_library(tmp_path_factory.mktemp("model_library") / "small.h5")


@pytest.fixture(scope="module")
def app(small_library):
    app = open_model_app(small_library).start()
    yield app
    app.stop()


@pytest.fixture(scope="module")
def direct(small_library) -> LatentSession:
    """The same model and clips through the façade directly, to compare the app against."""
    return LatentSession(DEFAULT_MODEL, small_library, DEFAULT_EXPERTS_SUMMARY, DEFAULT_NOMINAL_DIR)


def pick(session, name: str) -> None:
    session.browser.clip.value = name
    assert session.wait(JOB_TIMEOUT_S), f"simulating {name} took over {JOB_TIMEOUT_S} s"
    assert session.rollout is not None and session.rollout.name == name


def body_position(app, qpos: np.ndarray, body: str) -> np.ndarray:
    """(3,) world position of ``body`` at ``qpos``, by MuJoCo's own forward kinematics."""
    data = app.body.new_data()
    data.qpos[:] = qpos
    mujoco.mj_kinematics(app.body.model, data)
    return data.xpos[app.body.body_id(body)].copy()


def test_a_tab_plays_the_simulated_humanoid_beside_its_reference_ghost(app, direct):
    session = app.new_session(app.server, node_prefix="/sim")
    pick(session, WALK)
    rollout = session.rollout
    assert rollout.source == ONE_SHOT and rollout.simulated and session.playback.playing
    # The body plays LatentSession.imitate's qpos (deterministic: same latents, same physics).
    run = direct.imitate(WALK)
    np.testing.assert_allclose(rollout.qpos, run.qpos, atol=1e-9)
    np.testing.assert_allclose(rollout.latents, direct.latents(WALK), atol=1e-6)
    assert rollout.num_frames == run.clip_steps + 1

    session.transport.toggle()  # pause, then look at one frame
    session.playback.seek(20 * rollout.dt_s)
    session.tick(0.0)
    frame = session.frame_index
    assert frame == 20
    root = app.body.root_body_id
    sim_pelvis = np.array(session.scene.nodes[root].position)
    ghost_pelvis = np.array(session.ghost.nodes[root].position)
    np.testing.assert_allclose(sim_pelvis, body_position(app, run.qpos[frame], "root"), atol=1e-5)
    reference = ClipLibrary(DEFAULT_REFERENCES).load(WALK)
    np.testing.assert_allclose(ghost_pelvis, body_position(app, reference.qpos[frame], "root"), atol=1e-5)
    # Physics does not replay the kinematics exactly: the simulated body is not the reference.
    assert not np.allclose(run.qpos[frame], reference.qpos[frame], atol=1e-3)
    assert session.ghost.nodes[root].visible

    # Scores, as evaluate_clip computes them; the reward readout is the step's reward.
    expected = run_summary(run, direct.expert_returns[WALK])
    assert rollout.relative_return == expected["relative_return"]
    summary = session.imitation.summary.content
    assert f"Normalized length: {expected['normalized_length']:.2f}" in summary
    assert f"Relative return: {expected['relative_return']:.3f}" in summary
    assert f"{run.rewards[frame - 1]:.3f}" in session.imitation.reward.content
    assert (FAILED_MARK in summary) == (expected["relative_return"] < FAILED_RELATIVE_RETURN)

    session.imitation.ghost.value = False  # hide the ghost
    session.tick(0.0)
    assert not session.ghost.nodes[root].visible


def test_a_failed_imitation_is_marked():
    steps = 40
    rollout = Rollout(
        name="a clip", source=ONE_SHOT, qpos=np.zeros((11, 63)), dt_s=0.03, ghost=np.zeros((steps + 1, 63)),
        rewards=np.full(10, 0.2), survived_steps=10, total_steps=steps, relative_return=0.12,
        normalized_length=0.25,
    )
    text = rollout_markdown(rollout)
    assert rollout.failed and FAILED_MARK in text and "Relative return: 0.120" in text
    # After the fall the body holds its last state and earns no reward; the ghost goes on.
    np.testing.assert_array_equal(rollout.body_qpos(30), rollout.qpos[-1])
    assert rollout.reward_at(10) == pytest.approx(0.2) and rollout.reward_at(11) is None
    assert rollout.num_frames == steps + 1


def test_tabs_simulate_and_play_on_their_own(app):
    first = app.new_session(app.server, node_prefix="/one")
    second = app.new_session(app.server, node_prefix="/two")
    assert first.wait(JOB_TIMEOUT_S) and second.wait(JOB_TIMEOUT_S)
    pick(first, JOG)
    first.tick(0.3)
    assert second.rollout.name == SPIN and second.frame_index == 0 and not second.playback.playing
    assert first.frame_index == 10
    assert app.model.one_shot(JOG) is first.rollout  # one simulation shared by all tabs


def test_the_latent_map_fills_in_and_its_marker_follows_playback(app):
    session = app.new_session(app.server, node_prefix="/map")
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while not (app.model.latent_map().ready and app.model.latent_map().encoded == len(SMALL_CLIPS)):
        assert time.monotonic() < deadline, "the library was not encoded in time"
        time.sleep(0.05)
    pick(session, WALK)
    session.tick(0.0)
    view = session.latent_view
    assert view.drawn_clips == len(SMALL_CLIPS)
    assert f"{len(SMALL_CLIPS)} of {len(SMALL_CLIPS)} clips drawn" in view.status.content
    assert view.marker.visible
    start = np.array(view.marker.position)
    assert np.all(np.abs(start) <= 0.6)  # inside the 1 m box (clipped just outside at most)
    session.tick(0.5)
    assert not np.allclose(view.marker.position, start)  # the latent of a later step


def test_optimising_runs_in_the_background_then_plays_the_optimised_rollout(app, direct):
    session = app.new_session(app.server, node_prefix="/opt")
    pick(session, WALK)
    one_shot = session.rollout
    started = time.perf_counter()
    session.optimise()
    assert time.perf_counter() - started < 0.5  # returns at once: the work is on a worker
    assert session.imitation.optimise.disabled
    session.tick(0.1)  # the tab keeps playing meanwhile
    assert session.wait(JOB_TIMEOUT_S)
    assert not session.imitation.optimise.disabled
    outcome = app.model.optimised(WALK)
    rollout = session.rollout
    assert rollout is outcome.rollout and rollout.source == OPTIMISED and session.playback.playing
    assert set(session.rollouts) >= {ONE_SHOT, OPTIMISED}
    np.testing.assert_allclose(rollout.latents, outcome.result["latents"])
    assert len(outcome.result["search_returns"]) == 1 + QUICK_OPTIMISE.search_rounds  # the start, then the app's rounds
    # The optimised rollout is LatentSession.imitate with the optimised latents.
    np.testing.assert_allclose(rollout.qpos, direct.imitate(WALK, latents=outcome.result["latents"]).qpos, atol=1e-9)
    comparison = session.imitation.comparison.content
    for text in ("before", "after", f"{one_shot.relative_return:.3f}", f"{rollout.relative_return:.3f}",
                 f"{one_shot.survived_steps} / {one_shot.total_steps}",
                 f"{rollout.survived_steps} / {rollout.total_steps}"):
        assert text in comparison
    session.play_source(ONE_SHOT)  # back to the one-shot run
    assert session.rollout is one_shot


def test_a_splice_runs_and_plays_with_its_reference_ghost(app, direct):
    session = app.new_session(app.server, node_prefix="/splice")
    pick(session, WALK)
    panel = session.splice
    panel.add(WALK, 0, 20)
    panel.add(JOG, 0, 15)
    panel.add(SPIN, 0, 10)
    panel.remove(2)
    panel.move(1, -1)  # the jog first
    assert panel.specs == [f"{JOG}:0-15", f"{WALK}:0-20"]
    with pytest.raises(ValueError, match="start < end"):
        panel.add(WALK, 10, 5)

    session.run_splice(panel.specs, 3)
    assert session.wait(JOB_TIMEOUT_S)
    result = direct.splice(panel.specs, window=3)
    rollout = session.rollout
    assert rollout.source == SPLICE and session.rollouts[SPLICE] is rollout
    np.testing.assert_allclose(rollout.qpos, result.qpos, atol=1e-9)
    np.testing.assert_allclose(rollout.ghost, result.reference_qpos)
    verdict = "Stayed up" if result.stayed_up else "Fell"
    assert f"{verdict}**: survived {result.survived_steps} of {result.total_steps}" in panel.result.content

    session.run_splice([f"{WALK}:0-999"], 0)  # past the clip's end: a message, not a crash
    assert session.wait(JOB_TIMEOUT_S)
    assert "0 <= start < end <=" in session.last_error
    assert session.rollout is rollout and not panel.run.disabled


def test_the_app_uses_the_model_and_its_references_by_default():
    app = build_app(port=free_port())
    assert app.model is not None and app.library_path == DEFAULT_REFERENCES
    assert len(app.model.clips) == len(app.clips)
    plain = build_app(model=None, port=free_port())
    assert plain.model is None and plain.library_path == DEFAULT_LIBRARY
    with pytest.raises(FileNotFoundError):
        build_app(model="no/such/model.pt")
    assert "not simulated" in TITLE and "not simulated" not in MODEL_TITLE
