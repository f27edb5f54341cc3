"""The "Import a clip" panel: an upload button for BVH / AMC files, progress while the upload is
retargeted, prepared and imitated, and the clip's retarget report afterwards.

UI only: the work is :class:`npmp_studio.app.session_tools.SessionTools`'s, which calls
``show_*`` as it goes (from a worker thread; viser handles are safe to set from any thread).

Usage::

    panel = ImportPanel(client.gui, on_upload=lambda name, data: ..., max_megabytes=20)
    panel.show_stage("Retargeting walk.bvh", 0.3)
    panel.show_done(reference)       # the retarget report card
    panel.show_failed("walk.bvh: the file is empty")
"""

from __future__ import annotations

from typing import Callable

import viser

from npmp_studio.app.clip_browser import clip_markdown
from npmp_studio.clips.trajectory import ReferenceTrajectory

UPLOAD_LABEL = "Upload BVH / AMC"
ACCEPTED = ".bvh,.amc,.asf"
"""What the browser's file dialog offers (an .asf is accepted only to say it is not needed)."""


def help_markdown(max_megabytes: float, max_duration_s: float) -> str:
    return (
        f"A BVH (any humanoid rig) or a CMU AMC, up to {max_megabytes:g} MB; the first "
        f"{max_duration_s:g} s are used. AMC files are read on dm_control's CMU skeleton (the "
        "CMU subjects' own), so no ASF is needed. The clip joins this tab's list (the library "
        "file is not changed) and the NPMP imitates it."
    )


class ImportPanel:
    """Upload button, progress bar and status, and the imported clip's report card."""

    def __init__(
        self,
        gui: viser.GuiApi,
        *,
        on_upload: Callable[[str, bytes], None],
        max_megabytes: float,
        max_duration_s: float,
    ) -> None:
        self._on_upload = on_upload
        with gui.add_folder("Import a clip", expand_by_default=False):
            gui.add_markdown(help_markdown(max_megabytes, max_duration_s))
            self.button = gui.add_upload_button(UPLOAD_LABEL, icon=viser.Icon.UPLOAD, mime_type=ACCEPTED)
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.status = gui.add_markdown("")
            self.report = gui.add_markdown("")
        self.button.on_upload(self._uploaded)

    def show_stage(self, text: str, fraction: float) -> None:
        """A step of the import has started; ``fraction`` (0-1) of the work is done."""
        self.button.disabled = True
        self.progress.visible = True
        self.progress.value = round(100.0 * min(max(fraction, 0.0), 1.0), 1)
        self.status.content = text

    def show_done(self, reference: ReferenceTrajectory, summary: str) -> None:
        self.button.disabled = False
        self.progress.visible = False
        self.status.content = summary
        self.report.content = clip_markdown(reference)

    def show_failed(self, message: str) -> None:
        self.button.disabled = False
        self.progress.visible = False
        self.status.content = f"**Import failed**: {message}"

    def _uploaded(self, _event: viser.GuiEvent) -> None:
        upload = self.button.value
        self._on_upload(upload.name, upload.content)
