"""The drive mode in headless Chromium: start the shipped go-to-target policy from the GUI,
watch its humanoid move, click the floor and see the target follow the click."""

from __future__ import annotations

import os

import numpy as np
import pytest

from npmp_studio.app.viewer import MODEL_TITLE
from npmp_studio.facade import DEFAULT_HL_POLICIES, REPO_ROOT

from test_app_browser import CHROMIUM, browser, model_app, open_tab, wait_for  # noqa: F401  (fixtures)
from test_app_splice_browser import screen_of

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"no Chromium at {CHROMIUM}"),
    pytest.mark.skipif(not DEFAULT_HL_POLICIES["go_to_target"].is_file(), reason="no shipped go-to-target policy"),
]


def test_drive_mode_runs_the_policy_and_a_floor_click_moves_the_target(model_app, browser):
    page, session = open_tab(browser, model_app, MODEL_TITLE)
    try:
        assert session.drive is not None
        page.get_by_text("Drive (high-level policy)", exact=True).click()  # open the folder
        page.get_by_role("button", name="Start driving").click()
        wait_for(lambda: session.drive.last_frame is not None, "the first driven step", timeout_s=90)  # loads the policy and decoder; slower beside other jobs
        first = session.drive.last_frame.qpos.copy()
        wait_for(lambda: not np.allclose(session.drive.last_frame.qpos, first), "the humanoid to move", timeout_s=30)
        assert not session.playback.playing  # driving paused the clip's playback
        # A floor point in front of the camera: click where it shows on the canvas.
        camera = wait_for(lambda: session._target.camera if session._target.camera.image_width else None,
                          "the browser's camera")
        target = np.array([camera.look_at[0] + 1.0, camera.look_at[1], 0.0])
        x, y = screen_of(camera, target)
        page.mouse.click(x, y)
        wait_for(lambda: np.linalg.norm(session.drive.last_frame.target_xy - target[:2]) < 0.15,
                 "the target to move to the click", timeout_s=30)
        page.screenshot(path=str(REPO_ROOT / "runs" / "screenshots" / "drive.png"))
        page.get_by_role("button", name="Stop").click()
        wait_for(lambda: not session.drive.running, "driving to stop")
    finally:
        page.close()
