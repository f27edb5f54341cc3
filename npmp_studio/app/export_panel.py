"""The "Export" panel: the rollout on screen as a video (MP4 or GIF) or as arrays (.npz).

UI only: ``on_video(fmt)`` and ``on_data()`` are :class:`SessionTools`'s; it reports progress
back through ``show_progress`` / ``show_done`` / ``show_failed``.

Usage::

    panel = ExportPanel(client.gui, on_video=render, on_data=save)
    panel.format.value             # "MP4" or "GIF"
"""

from __future__ import annotations

from typing import Callable

import viser

VIDEO_LABEL = "Export video"
DATA_LABEL = "Export data (.npz)"
VIDEO_FORMATS = ("MP4", "GIF")


class ExportPanel:
    """Format choice, the two export buttons, progress and status."""

    def __init__(self, gui: viser.GuiApi, *, on_video: Callable[[str], None], on_data: Callable[[], None]) -> None:
        with gui.add_folder("Export", expand_by_default=False):
            self.format = gui.add_dropdown("Video format", VIDEO_FORMATS, initial_value=VIDEO_FORMATS[0])
            self.video = gui.add_button(VIDEO_LABEL, icon=viser.Icon.MOVIE)
            self.data = gui.add_button(DATA_LABEL, icon=viser.Icon.DOWNLOAD)
            self.progress = gui.add_progress_bar(0.0, visible=False)
            self.status = gui.add_markdown("")
        self.video.on_click(lambda _event: on_video(str(self.format.value).lower()))
        self.data.on_click(lambda _event: on_data())

    def show_progress(self, text: str, fraction: float) -> None:
        self.video.disabled = True
        self.progress.visible = True
        self.progress.value = round(100.0 * min(max(fraction, 0.0), 1.0), 1)
        self.status.content = text

    def show_done(self, text: str) -> None:
        self.video.disabled = False
        self.progress.visible = False
        self.status.content = text

    def show_failed(self, text: str) -> None:
        self.show_done(f"**Export failed**: {text}")
