"""The tab's tools in headless Chromium: upload a short BVH through viser's file input and watch
the NPMP imitate it; download the rollout as .npz and MP4; show the expert and the error
colours. Screenshots are kept under pytest's tmp folder (the test prints where)."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from npmp_studio.app.export_panel import DATA_LABEL, VIDEO_LABEL
from npmp_studio.app.expert_view import CHECKBOX_LABEL
from npmp_studio.app.rollout import ONE_SHOT
from npmp_studio.app.session_tools import COLOUR_LABEL
from npmp_studio.app.video import VideoConfig
from npmp_studio.app.viewer import MODEL_TITLE

from test_app_browser import CHROMIUM, GUI_TIMEOUT_MS, browser, model_app, open_tab, pick_in_dropdown, wait_for  # noqa: F401
from test_app_tools import WALK, short_amc_bytes, short_bvh_bytes

IMPORT_TIMEOUT_S = 120.0
"""Parse, retarget, prepare (~4 s for 22 frames) and imitate, on a busy 2-core machine."""

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"no Chromium at {CHROMIUM}"),
]


def open_folder(page, label: str) -> None:
    """Expand a GUI folder that starts collapsed."""
    page.get_by_text(label, exact=True).first.click()


def test_an_uploaded_bvh_is_imported_imitated_and_exported(model_app, browser, tmp_path):
    app = model_app
    page, session = open_tab(browser, app, MODEL_TITLE)
    assert session.wait(60.0)
    # Small, short videos: the test checks the path, not the picture quality.
    session.tools.config = dataclasses.replace(
        session.tools.config, mp4=VideoConfig(width=160, height=120, max_frames=10)
    )

    upload = tmp_path / "002_03.bvh"
    upload.write_bytes(short_bvh_bytes())
    open_folder(page, "Import a clip")
    page.locator("input[type=file]").first.set_input_files(str(upload))  # viser's hidden input
    wait_for(lambda: session.rollout is not None and session.rollout.name == "upload_002_03",
             "the upload to be imitated", timeout_s=IMPORT_TIMEOUT_S)
    assert session.rollout.source == ONE_SHOT and session.playback.playing and session.last_error is None
    page.get_by_text("Imported upload_002_03").wait_for(timeout=GUI_TIMEOUT_MS)
    page.get_by_text("Retarget quality").first.wait_for(timeout=GUI_TIMEOUT_MS)
    page.wait_for_timeout(500)
    page.screenshot(path=str(tmp_path / "imported.png"))

    open_folder(page, "Export")
    with page.expect_download(timeout=GUI_TIMEOUT_MS) as download_info:
        page.get_by_role("button", name=DATA_LABEL).click()
    saved = tmp_path / download_info.value.suggested_filename
    download_info.value.save_as(saved)
    assert saved.name == "upload_002_03_one-shot.npz"
    arrays = np.load(saved, allow_pickle=False)
    np.testing.assert_array_equal(arrays["qpos"], session.rollout.qpos)
    assert str(arrays["model_id"]) == app.model.session.model_id and arrays["latents"].shape[0] == 16

    with page.expect_download(timeout=120_000) as download_info:
        page.get_by_role("button", name=VIDEO_LABEL).click()
    video = tmp_path / download_info.value.suggested_filename
    download_info.value.save_as(video)
    assert video.name == "upload_002_03_one-shot.mp4"
    import imageio.v3 as iio

    assert iio.imread(video, extension=".mp4").shape[:3] == (10, 120, 160)

    bad = tmp_path / "other.amc"
    bad.write_bytes(short_amc_bytes().replace(b"rtibia", b"rshin"))
    page.locator("input[type=file]").first.set_input_files(str(bad))
    page.get_by_text("Import failed: other.amc: frame 1 does not list").first.wait_for(timeout=60_000)
    page.screenshot(path=str(tmp_path / "import_error.png"))
    assert session.rollout.name == "upload_002_03"  # still playing the good upload
    print(f"screenshots in {tmp_path}")
    page.close()


def test_the_expert_and_the_error_colours_show_in_the_browser(model_app, browser, tmp_path):
    app = model_app
    page, session = open_tab(browser, app, MODEL_TITLE)
    pick_in_dropdown(page, "Clip", WALK)
    wait_for(lambda: session.rollout is not None and session.rollout.name == WALK, "the walk's simulation", 60.0)
    open_folder(page, "Compare") if page.get_by_text(COLOUR_LABEL).count() == 0 else None
    page.get_by_text(CHECKBOX_LABEL).click()
    page.get_by_text(COLOUR_LABEL).click()
    wait_for(lambda: session.tools.expert.run is not None, "the expert's run", 60.0)
    root = session.tools.expert.body.nodes[app.body.root_body_id]
    wait_for(lambda: root.visible, "the expert's body", 60.0)
    page.get_by_text(f"Expert of {WALK}").wait_for(timeout=GUI_TIMEOUT_MS)
    wait_for(lambda: session.tools.colouring.active, "the error colours", 60.0)
    page.wait_for_timeout(700)
    page.screenshot(path=str(tmp_path / "expert_and_colours.png"))
    print(f"screenshot in {tmp_path}")
    page.close()
