"""The splice board and the latent map in headless Chromium, driven by the mouse on the 3D
canvas: segments dragged from the palette onto the timeline, reordered and dropped off it, then
run; a click on a clip's latent trajectory jumps playback to that clip and step.

Screen positions come from the camera the browser reports (position, orientation, vertical
field of view, canvas size): a pinhole projection of the scene nodes' world positions.
Screenshots go to ``runs/screenshots/``.
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import numpy as np
import pytest
from viser import transforms as tf

from npmp_studio.app.rollout import ONE_SHOT, SPLICE
from npmp_studio.app.splice_board import DropOutcome
from npmp_studio.app.splice_panel import ADD_LABEL, MARK_END, MARK_START, RUN_LABEL
from npmp_studio.app.viewer import MODEL_TITLE
from npmp_studio.facade import REPO_ROOT

from test_app_browser import (  # noqa: F401  (fixtures)
    CHROMIUM, GUI_TIMEOUT_MS, JOB_TIMEOUT_MS, browser, client_id_of, gui_input, model_app, open_tab, wait_for,
)
from test_app_model import JOG, SMALL_CLIPS, SPIN, WALK

SCREENSHOTS = REPO_ROOT / "runs" / "screenshots"
STEPS_PER_DRAG = 4
"""Pointer moves of a drag: viser starts a drag only once the pointer has travelled past a small
threshold with the button down, and reports where it is let go; a few moves are enough (each
costs a frame of software WebGL here, about half a second under load)."""

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"no Chromium at {CHROMIUM}"),
]


def screen_of(camera, world: np.ndarray) -> tuple[float, float]:
    """Pixel (x, y) on the canvas of the world point (3,), through the client's camera."""
    rotation = tf.SO3(np.asarray(camera.wxyz)).as_matrix()  # camera to world, OpenCV axes
    local = rotation.T @ (np.asarray(world, dtype=float) - np.asarray(camera.position))
    assert local[2] > 0.0, f"{world} is behind the camera"
    focal = camera.image_height / 2.0 / math.tan(camera.fov / 2.0)
    return (float(local[0] / local[2] * focal + camera.image_width / 2.0),
            float(local[1] / local[2] * focal + camera.image_height / 2.0))


def drag(page, start: tuple[float, float], end: tuple[float, float]) -> None:
    page.mouse.move(*start)
    page.mouse.down()
    for i in range(1, STEPS_PER_DRAG + 1):
        f = i / STEPS_PER_DRAG
        page.mouse.move(start[0] + f * (end[0] - start[0]), start[1] + f * (end[1] - start[1]))
    page.wait_for_timeout(100)
    page.mouse.up()


def shoot(page, name: str) -> Path:
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.screenshot(path=str(path))
    return path


@pytest.fixture()
def tab(model_app, browser):
    app = model_app
    page, session = open_tab(browser, app, MODEL_TITLE)
    camera = app.server.get_clients()[client_id_of(app, session)].camera
    wait_for(lambda: camera.update_timestamp != 0.0, "the browser's camera")
    canvas = page.locator("canvas").first.bounding_box()  # pixels of the page = of the canvas
    assert (canvas["x"], canvas["y"], canvas["width"]) == (0, 0, camera.image_width)
    assert session.wait(60.0)
    yield app, page, session, camera
    page.close()


def test_a_splice_built_by_drag_and_drop_runs_in_physics(tab):
    app, page, session, camera = tab
    panel = session.splice
    board, view = panel.board, panel.view
    layout, pose = board.layout, view.pose
    started = time.perf_counter()

    session.browser.clip.value = WALK
    wait_for(lambda: session.rollout is not None and session.rollout.name == WALK, "the walk's run", 60.0)
    page.get_by_role("button", name="Pause").click()
    wait_for(lambda: not session.playback.playing, "the pause")
    page.get_by_text("Splice", exact=True).click()  # open the folder
    # Mark 0-20 of the walk from the scrub position with the GUI's buttons. Each number is first
    # set away from the step it is to take, so that the wait sees the click handled: "Start step"
    # is 0 already, and a click handled only after the seek to step 20 would mark 20-20.
    for step, mark, number in ((0, MARK_START, panel.start), (20, MARK_END, panel.end)):
        number.value = step + 7
        session.playback.seek(step * session.rollout.dt_s)
        session.tick(0.0)
        page.get_by_role("button", name=mark).click()
        wait_for(lambda: int(number.value) == step, f"{mark} at {step}")
    session.last_error = None
    page.get_by_role("button", name=ADD_LABEL).click()
    wait_for(lambda: len(board.palette) == 1 or session.last_error, "the palette")
    assert len(board.palette) == 1, session.last_error
    # Two more as the button adds them (each GUI click costs seconds of software WebGL here).
    panel.add_to_palette(WALK, 10, 30)
    panel.add_to_palette(JOG, 0, 15)
    walk_a, walk_b, jog = board.palette
    assert [walk_a.spec, walk_b.spec, jog.spec] == [f"{WALK}:0-20", f"{WALK}:10-30", f"{JOG}:0-15"]
    page.wait_for_timeout(500)
    shoot(page, "splice_1_palette")

    def box_xy(uid: int) -> tuple[float, float]:
        return screen_of(camera, view.world_centre(uid))

    def board_xy(u: float, v: float) -> tuple[float, float]:
        return screen_of(camera, pose.to_world([u, 0.0, v]))

    strip_left = -layout.strip_length_m / 2.0
    # 1. The first walk segment onto the middle of the strip.
    drag(page, box_xy(walk_a.uid), board_xy(0.0, layout.timeline_v_m))
    wait_for(lambda: len(board.timeline) == 1, "the first drop")
    assert panel.last_drop is DropOutcome.INSERTED and board.specs == [walk_a.spec]
    # 2. The jog onto the strip's left end: before the walk.
    drag(page, box_xy(jog.uid), board_xy(strip_left + 0.05, layout.timeline_v_m))
    wait_for(lambda: len(board.timeline) == 2, "the second drop")
    assert board.specs == [jog.spec, walk_a.spec]
    # 3. The second walk segment onto the right end.
    drag(page, box_xy(walk_b.uid), board_xy(-strip_left, layout.timeline_v_m))
    wait_for(lambda: len(board.timeline) == 3, "the third drop")
    assert board.specs == [jog.spec, walk_a.spec, walk_b.spec]
    page.wait_for_timeout(300)
    shoot(page, "splice_2_timeline")
    # 4. Reorder: the jog (first) dragged past the last box's centre goes last.
    page.wait_for_timeout(200)
    first = board.timeline[0]
    drag(page, box_xy(first.uid), board_xy(-strip_left, layout.timeline_v_m))
    wait_for(lambda: board.specs == [walk_a.spec, walk_b.spec, jog.spec], "the reorder")
    assert panel.last_drop is DropOutcome.MOVED
    # 5. The second walk segment dragged off the board, below the strip: removed.
    page.wait_for_timeout(200)
    middle = board.timeline[1]
    drag(page, box_xy(middle.uid), board_xy(0.0, layout.timeline_v_m - 0.5))
    wait_for(lambda: len(board.timeline) == 2, "the removal")
    assert board.specs == [walk_a.spec, jog.spec] and panel.last_drop is DropOutcome.REMOVED
    assert middle.uid not in view.boxes and len(board.palette) == 3

    window = gui_input(page, "Transition window (steps)")
    window.fill("3")
    window.press("Enter")
    wait_for(lambda: int(panel.window.value) == 3, "the transition window")
    page.get_by_role("button", name=RUN_LABEL).click()
    page.get_by_text("survived").wait_for(timeout=JOB_TIMEOUT_MS)
    rollout = session.rollout
    assert rollout.source == SPLICE and rollout.name == " + ".join(board.specs)
    # 20 + 3 + 15 steps: the two segments and the transition between them.
    assert rollout.total_steps == 20 + 3 + 15
    verdict = "Stayed up" if not rollout.failed else "Fell"
    assert page.get_by_text(verdict).count() >= 1
    page.wait_for_timeout(700)
    shoot(page, "splice_3_run")
    print(f"splice by drag and drop in {time.perf_counter() - started:.1f} s; {verdict.lower()}: "
          f"{rollout.survived_steps} of {rollout.total_steps} steps")


def test_a_click_on_the_latent_map_jumps_playback_to_that_clip_and_step(tab):
    app, page, session, camera = tab
    deadline = time.monotonic() + 60.0
    while app.model.latent_map().encoded < len(SMALL_CLIPS):
        assert time.monotonic() < deadline, "the library was not encoded in time"
        time.sleep(0.05)
    session.browser.clip.value = SPIN
    wait_for(lambda: session.rollout is not None and session.rollout.name == SPIN, "the spin's run", 60.0)
    if session.playback.playing:  # paused: the map (which follows the pelvis) stands still
        session.transport.toggle()
    session.tick(0.0)
    view = session.latent_view
    wait_for(lambda: set(view.tracks_drawn) == set(SMALL_CLIPS), "the map's tracks")
    page.wait_for_timeout(500)

    # The walk's point that stands clearest on screen of every other clip's points.
    screens = {clip: np.array([screen_of(camera, view.world_point(clip, i)) for i in range(len(track))])
               for clip, track in view.tracks_drawn.items()}
    others = np.concatenate([points for clip, points in screens.items() if clip != WALK])
    clearance = np.min(np.linalg.norm(screens[WALK][:, None] - others[None], axis=2), axis=1)
    step = int(np.argmax(clearance[2:-2])) + 2  # not an end: its neighbours on both sides
    assert clearance[step] > 8.0, f"the walk's track lies under the others on screen ({clearance[step]:.1f} px)"
    x, y = screens[WALK][step]
    shoot(page, "latent_map_before_click")
    page.mouse.click(x, y)
    wait_for(lambda: view.last_pick is not None, "the click on the map")
    pick = view.last_pick
    # The step clicked, or one of the walk's that lies under the cursor with it (a periodic
    # walk's latent track may pass the same place twice).
    under_cursor = np.linalg.norm(screens[WALK][pick.step] - np.array([x, y])) <= 4.0
    assert pick.clip == WALK and (abs(pick.step - step) <= 1 or under_cursor), (pick, step)
    wait_for(lambda: session.rollout.name == WALK, "the jump to the walk", 60.0)
    assert session.rollout.source == ONE_SHOT and session.playback.playing
    frame = session.frame_index
    assert pick.step <= frame <= pick.step + 10  # from the step clicked (and playing on since)
    page.wait_for_timeout(300)
    shoot(page, "latent_map_after_click")
