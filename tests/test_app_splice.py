"""With the trained model, without a browser: segments marked on the playing clip go to the
palette, drops on the board build the timeline that a run splices; a pick on the latent map jumps
playback; an optimisation can be cancelled between Adam steps.

Real data: models/npmp.pt and the three short clips of test_app_model.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from npmp_studio.analysis.optimise import OptimisationCancelled, OptimiseConfig, optimise_latents, reference_demonstration
from npmp_studio.app.latent_pick import nearest_track_point
from npmp_studio.app.rollout import ONE_SHOT, SPLICE
from npmp_studio.app.splice_board import DropOutcome
from npmp_studio.app.splice_board_view import DRAG_DEPTH_M
from npmp_studio.app.splice_panel import MARK_END, MARK_START
from npmp_studio.model.imitation import encode_reference, make_env

from test_app_model import JOB_TIMEOUT_S, JOG, SMALL_CLIPS, WALK, app, direct, pick, small_library  # noqa: F401


class _Click:
    """What a button group's on_click gets: ``event.target.value``."""

    def __init__(self, value: str) -> None:
        self.target = type("Target", (), {"value": value})()


def test_segments_marked_on_the_clip_and_dropped_on_the_board_are_spliced(app, direct):
    session = app.new_session(app.server, node_prefix="/board")
    pick(session, WALK)
    panel, layout = session.splice, session.splice.board.layout
    session.transport.toggle()  # pause; mark steps 5 and 25 from the scrub position
    for step, mark in ((5, MARK_START), (25, MARK_END)):
        session.playback.seek(step * session.rollout.dt_s)
        session.tick(0.0)
        panel._mark(mark)
    panel._add_current()
    pick(session, JOG)
    panel.add_to_palette(JOG, 0, 15)
    walk, jog = panel.board.palette
    assert walk.spec == f"{WALK}:5-25" and set(panel.view.boxes) == {walk.uid, jog.uid}

    panel.dropped(walk.uid, 0.0, layout.timeline_v_m)
    assert panel.last_drop is DropOutcome.INSERTED
    panel.dropped(jog.uid, -layout.strip_length_m / 2.0, layout.timeline_v_m)  # before the walk
    assert panel.specs == [f"{JOG}:0-15", f"{WALK}:5-25"]
    assert f"1. {JOG}:0-15" in panel.listing.content
    # The boxes on the board: two palette, two timeline, each where the board says.
    assert len(panel.view.boxes) == 4
    for slot in panel.board.timeline_slots(window=0):
        np.testing.assert_allclose(panel.view.boxes[slot.item.uid].position, [slot.u, 0.0, slot.v])
    first = panel.board.timeline[0]
    panel.dropped(first.uid, 0.0, -0.5)  # off the strip: gone, its box too
    assert panel.specs == [f"{WALK}:5-25"] and first.uid not in panel.view.boxes
    panel.dropped(jog.uid, layout.strip_length_m / 2.0, layout.timeline_v_m)  # after the walk

    panel.window.value = 3
    session.run_splice(panel.specs, int(panel.window.value))
    assert session.wait(JOB_TIMEOUT_S)
    result = direct.splice([f"{WALK}:5-25", f"{JOG}:0-15"], window=3)
    assert session.rollout.source == SPLICE
    np.testing.assert_allclose(session.rollout.qpos, result.qpos, atol=1e-9)
    verdict = "Stayed up" if result.stayed_up else "Fell"
    assert f"{verdict}**: survived {result.survived_steps} of {result.total_steps}" in panel.result.content
    panel._mark(MARK_START)  # a splice plays: no step of a library clip to mark
    assert "no clip of the library" in session.last_error


class _Drag:
    """The fields of a viser.SceneNodeDragEvent that the board reads (world m)."""

    def __init__(self, phase: str, start: np.ndarray, end: np.ndarray) -> None:
        self.phase, self.start_position, self.end_position = phase, tuple(start), tuple(end)


def test_a_dragged_box_follows_the_pointer_and_its_drop_lands_where_it_is_let_go(app):
    session = app.new_session(app.server, node_prefix="/drag")
    assert session.wait(JOB_TIMEOUT_S)
    panel = session.splice
    view, layout, pose = panel.view, panel.board.layout, panel.view.pose
    item = panel.add_to_palette(WALK, 0, 20)
    box = view.boxes[item.uid]
    rest = np.array(box.position)
    grab = pose.to_world(rest + [0.05, -layout.box_depth_m / 2.0, 0.02])  # off-centre, front face
    pointer = pose.to_world([0.3, -0.2, layout.timeline_v_m + 0.02])       # over the strip
    view._drag(item.uid, _Drag("start", grab, grab))
    view._drag(item.uid, _Drag("update", grab, pointer))
    # The box keeps the grab offset, rides in front of the board, and has not dropped yet.
    np.testing.assert_allclose(box.position, [0.25, DRAG_DEPTH_M, layout.timeline_v_m], atol=1e-9)
    assert panel.specs == []
    view._drag(item.uid, _Drag("end", pointer, pointer))
    assert panel.last_drop is DropOutcome.INSERTED and panel.specs == [f"{WALK}:0-20"]
    np.testing.assert_allclose(box.position, rest)  # the palette box went home; a copy is on the strip
    (slot,) = panel.board.timeline_slots(window=0)
    np.testing.assert_allclose(view.boxes[slot.item.uid].position, [slot.u, 0.0, slot.v])
    assert session.splice.view.frame.name == "/drag_splice_board"  # each tab its own board


def test_a_pick_on_the_latent_map_jumps_to_that_clip_and_step(app):
    session = app.new_session(app.server, node_prefix="/jump")
    pick(session, WALK)
    session.transport.toggle()
    session.jump(WALK, 12)  # the clip playing: a seek, playing on from there
    assert session.frame_index == 12 and session.playback.playing
    session.jump(JOG, 7)  # another clip: picked, and started at step 7 when its run arrives
    assert session.wait(JOB_TIMEOUT_S)
    assert session.rollout.name == JOG and session.rollout.source == ONE_SHOT
    assert session.frame_index == 7 and session.browser.clip.value == JOG

    # The map's pick: a ray straight through a drawn point of the walk, from in front of the map.
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while app.model.latent_map().encoded < len(SMALL_CLIPS):
        assert time.monotonic() < deadline, "the library was not encoded in time"
        time.sleep(0.05)
    session.tick(0.0)
    view = session.latent_view
    assert set(view.tracks_drawn) == set(SMALL_CLIPS)
    step = 20
    target = view.world_point(WALK, step)
    expected = nearest_track_point(target - [0.0, 3.0, 0.0], [0.0, 1.0, 0.0],
                                   {c: t + view.frame.position for c, t in view.tracks_drawn.items()})
    point = view.pick(target - [0.0, 3.0, 0.0], [0.0, 1.0, 0.0])
    assert point == expected and point.distance_m < 1e-6
    assert session.wait(JOB_TIMEOUT_S)
    assert session.rollout.name == point.clip and session.frame_index == point.step
    assert view.pick([0.0, -3.0, 5.0], [0.0, 1.0, 0.0]) is None  # over the map: nothing


def test_an_optimisation_stops_at_the_adam_step_it_is_cancelled_at(direct):
    model = direct.model
    env = make_env(direct.library.load(WALK))
    initial = encode_reference(model, env)
    demo = reference_demonstration(direct.library.load(WALK))
    done: list[int] = []
    with pytest.raises(OptimisationCancelled, match="after 3 of 60"):
        optimise_latents(model, demo, initial, OptimiseConfig(), should_stop=lambda: len(done) >= 3,
                         progress=lambda step, total: done.append(step))
    assert done == [1, 2, 3]
    assert all(p.requires_grad for p in model.parameters())  # the shared model left trainable


def test_cancel_in_the_app_ends_the_optimisation_and_caches_nothing(app):
    session = app.new_session(app.server, node_prefix="/cancel")
    pick(session, JOG)
    panel = session.imitation
    started = threading.Event()
    original = panel.show_progress

    def progress(done: int, total: int) -> None:  # cancel as soon as the first step is done
        original(done, total)
        if done == 1:
            session.cancel_optimise()
            started.set()

    panel.show_progress = progress
    session.optimise()
    assert panel.progress.visible and panel.cancel.visible
    assert session.wait(JOB_TIMEOUT_S) and started.is_set()
    assert "cancelled" in panel.comparison.content
    assert app.model.optimised(JOG) is None and not panel.optimise.disabled
    assert not panel.progress.visible and not panel.cancel.visible
    assert 0.0 < panel.progress.value < 100.0
    assert session.rollout.source == ONE_SHOT
    torch.set_num_threads(1)
