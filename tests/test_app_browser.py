"""The viewer in headless Chromium: pick a clip in the GUI, watch the humanoid move, pause it."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from npmp_studio.app.imitation_panel import OPTIMISE_LABEL
from npmp_studio.app.rollout import ONE_SHOT, OPTIMISED
from npmp_studio.app.viewer import MODEL_TITLE, TITLE, StudioApp
from npmp_studio.clips.library import write_library
from npmp_studio.facade import DEFAULT_MODEL, DEFAULT_REFERENCES

from test_app import free_port, open_studio, small_clips
from test_app_model import WALK, open_model_app, write_small_library

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]
GUI_TIMEOUT_MS = 30_000
JOB_TIMEOUT_MS = 300_000
"""For what waits on a worker's job (an optimisation, a splice run): minutes under load here.
A bound, not a speed claim: the walk's latent optimisation alone takes ~60 s on this 2-core
machine (without the experts' stored gains, which a fresh clone lacks, it fits them first),
and beside the app's playback and software WebGL it passed 120 s in one CI run."""
VIEWPORT = {"width": 900, "height": 600}
"""Small: Chromium renders WebGL in software here, and every open tab costs CPU."""
SCENE_REGION = {"x": 0, "y": 150, "width": 540, "height": 450}
"""Part of the page with the 3D view (the humanoid in the middle) and none of the GUI panel."""

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"no Chromium at {CHROMIUM}"),
]


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    path = tmp_path_factory.mktemp("library") / "library.h5"
    write_library(path, small_clips())
    app = StudioApp(open_studio(path), port=free_port()).start()
    yield app
    app.stop()


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


def open_tab(browser, app, title: str = TITLE):
    """A new tab on the app, once its GUI is up; returns (page, its server-side session)."""
    before = set(app.sessions)
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(app.url)
    page.get_by_text(title).wait_for(timeout=GUI_TIMEOUT_MS)
    wait_for(lambda: set(app.sessions) - before, "the tab's session")
    (client_id,) = set(app.sessions) - before
    return page, app.sessions[client_id]


def client_id_of(app, session) -> int:
    (client_id,) = [cid for cid, s in app.sessions.items() if s is session]
    return client_id


def wait_for(condition, what: str, timeout_s: float = 30.0):
    """Poll ``condition`` until it is truthy; 30 s: a GUI event's round trip takes seconds of
    software WebGL when the 2 cores are busy."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def scene_pixels(page) -> np.ndarray:
    """(H, W) grey levels of the 3D view."""
    from io import BytesIO

    from PIL import Image

    png = page.screenshot(clip=SCENE_REGION)
    return np.asarray(Image.open(BytesIO(png)).convert("L"), dtype=float)


def gui_input(page, label: str):
    """The input on the GUI row labelled ``label`` (viser's text inputs lack a label ``for``)."""
    return page.locator(
        f'xpath=//label[text()="{label}"]/ancestor::div[contains(@class, "mantine-Flex-root")][1]'
        "//input[not(@type='hidden')]"
    ).first


def expect_value(locator, value: str) -> None:
    from playwright.sync_api import expect

    expect(locator).to_have_value(value, timeout=GUI_TIMEOUT_MS)


def pick_in_dropdown(page, label: str, option: str) -> None:
    gui_input(page, label).click()
    page.get_by_role("option", name=option, exact=True).click()


def test_picking_a_clip_in_the_browser_plays_it_and_pause_stops_it(app, browser):
    page, session = open_tab(browser, app)
    root = session.scene.nodes[app.body.root_body_id]
    assert session.reference.name == "stand_still" and not session.playback.playing

    pick_in_dropdown(page, "Clip", "walk_forward")
    # Both: the pick sets the reference, then updates the clip card, then loads and plays it
    # (a slow card update under load leaves a moment with the new reference not yet playing).
    wait_for(lambda: session.reference.name == "walk_forward" and session.playback.playing, "walk_forward to play")
    page.get_by_text("Duration: 1.80 s").wait_for(timeout=GUI_TIMEOUT_MS)  # its card
    start_x = float(root.position[0])
    before = scene_pixels(page)
    page.wait_for_timeout(1000)
    after = scene_pixels(page)
    assert float(root.position[0]) != start_x  # the pelvis walks along x
    assert np.abs(after - before).mean() > 0.5, "the 3D view did not change while playing"

    camera = app.server.get_clients()[client_id_of(app, session)].camera
    gui_input(page, "Follow").check()
    wait_for(
        lambda: np.allclose(camera.look_at, session.scene.root_position, atol=0.1),
        "the camera to follow the pelvis",
    )

    page.get_by_role("button", name="Pause").click()
    wait_for(lambda: not session.playback.playing, "the pause to arrive")
    page.get_by_role("button", name="Play").wait_for(timeout=GUI_TIMEOUT_MS)
    paused_x = float(root.position[0])

    # The browser eases the camera to the last follow target, longer on a loaded machine: the
    # view must come to rest (two frames 0.5 s apart the same) and the pelvis stay put.
    def at_rest() -> bool:
        first = scene_pixels(page)
        page.wait_for_timeout(500)
        return np.abs(scene_pixels(page) - first).mean() < 0.01

    wait_for(at_rest, "the 3D view to come to rest while paused")
    assert float(root.position[0]) == paused_x

    gui_input(page, "Search").fill("arm")  # matches wave_right's description
    wait_for(lambda: session.reference.name == "wave_right", "the search to pick wave_right")
    expect_value(gui_input(page, "Clip"), "wave_right")
    page.close()


def test_a_second_tab_browses_on_its_own(app, browser):
    first_page, first = open_tab(browser, app)
    second_page, second = open_tab(browser, app)
    pick_in_dropdown(first_page, "Split", "held_out")
    wait_for(lambda: first.reference.name == "wave_right", "the first tab to pick wave_right")
    # Its run is simulated in the background after the pick, and plays when it arrives.
    wait_for(lambda: first.playback.playing, "the first tab's run to arrive and play")
    assert second.reference.name == "stand_still" and not second.playback.playing
    expect_value(gui_input(second_page, "Clip"), "stand_still")
    first_page.close()
    wait_for(lambda: first not in app.sessions.values(), "the closed tab's session to go")
    second_page.close()


@pytest.fixture(scope="module")
def model_app(tmp_path_factory):
    if not (DEFAULT_MODEL.is_file() and DEFAULT_REFERENCES.is_file()):
        pytest.skip(f"needs the model {DEFAULT_MODEL} and the references {DEFAULT_REFERENCES}")
    app = open_model_app(write_small_library(tmp_path_factory.mktemp("model_library") / "small.h5"))
    app.start()
    yield app
    app.stop()


def test_with_the_model_a_picked_clip_plays_simulated_and_optimising_reports_before_after(
    model_app, browser
):
    app = model_app
    page, session = open_tab(browser, app, MODEL_TITLE)
    assert page.get_by_text(TITLE).count() == 0  # no "not simulated" claim

    pick_in_dropdown(page, "Clip", WALK)
    # The rollout arrives, then playback starts (two steps on the session's thread).
    wait_for(lambda: session.rollout is not None and session.rollout.name == WALK and session.playback.playing,
             "the walk's simulation to play")
    assert session.rollout.source == ONE_SHOT
    page.get_by_text("Normalized length").wait_for(timeout=GUI_TIMEOUT_MS)
    page.get_by_text("Tracking reward at step").wait_for(timeout=GUI_TIMEOUT_MS)
    root = session.scene.nodes[app.body.root_body_id]
    start = np.array(root.position)
    before = scene_pixels(page)
    # Within the GUI timeout, not a fixed 700 ms: one CI run saw no frame advance in 700 ms.
    wait_for(lambda: not np.allclose(root.position, start), "the humanoid to move while playing")

    # The humanoid is a small part of the view (and the follow camera keeps it in place): the
    # check is that a visible share of the pixels changes, within the GUI timeout (a loaded
    # machine renders slowly; a view that never updates fails).
    def view_changed() -> bool:
        return (np.abs(scene_pixels(page) - before) > 10).mean() > 0.002  # grey levels 0-255

    wait_for(view_changed, "the 3D view to change while playing")

    page.get_by_role("button", name=OPTIMISE_LABEL).click()
    page.get_by_text(f"Optimised {WALK}").wait_for(timeout=JOB_TIMEOUT_MS)  # the before/after table
    wait_for(lambda: session.rollout.source == OPTIMISED, "the optimised rollout to play", timeout_s=JOB_TIMEOUT_MS / 1000)
    outcome = app.model.optimised(WALK)
    page.get_by_role("cell", name=f"{outcome.rollout.survived_steps} / {outcome.rollout.total_steps}").first.wait_for(
        timeout=GUI_TIMEOUT_MS
    )
    expect_value(gui_input(page, "Rollout"), OPTIMISED)
    page.close()
