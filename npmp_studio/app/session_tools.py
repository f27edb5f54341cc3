"""A tab's tools beside playback: import a clip from the browser, export what is on screen,
show the clip's expert as a third humanoid, colour the humanoid by its tracking error.

``ViewerSession`` builds one per tab and calls ``pose(rollout, frame)`` whenever it poses its
nodes, and ``imported_clip(name)`` when a clip is picked (an upload plays from here, not from
the library). The long work runs off the UI thread: imports and expert runs on the model's
worker threads (``ModelService.submit``), video rendering in a child process watched by a
thread of its own. All state changes happen under the tab's lock (the one ``ViewerSession``
holds while it poses), so a tool never races the clock.

Usage (what ``ViewerSession`` does)::

    tools = SessionTools(host=session, target=client, lock=session_lock, body=body,
                         node_prefix="/humanoid", model=service, report=notify)
    tools.upload("walk.bvh", data)           # returns at once; the clip plays when ready
    tools.export_video("gif")                # a download arrives in the tab when rendered
    tools.pose(rollout, frame)               # expert body and error colours follow playback
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Protocol

import viser

from npmp_studio.analysis.body_error import ErrorColourScale
from npmp_studio.app.body_colouring import BodyColouring, legend_markdown
from npmp_studio.app.export import export_name, human_size, rollout_npz
from npmp_studio.app.export_panel import ExportPanel
from npmp_studio.app.expert_view import ExpertView
from npmp_studio.app.import_panel import ImportPanel
from npmp_studio.app.rollout import ONE_SHOT, OPTIMISED, Rollout
from npmp_studio.app.scene import HumanoidScene
from npmp_studio.app.video import VideoConfig, render_video
from npmp_studio.clips.upload import MIB, UploadConfig
from npmp_studio.errors import ClipImportError
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES_WORK
from npmp_studio.humanoid import Humanoid

if TYPE_CHECKING:
    from npmp_studio.analysis.expert_rollout import ExpertRun
    from npmp_studio.app.clip_browser import ClipBrowser
    from npmp_studio.app.model_service import ModelService
    from npmp_studio.clips.trajectory import ReferenceTrajectory

COLOUR_LABEL = "Colour by tracking error"
_PREPARE_S_PER_FRAME = 0.3
"""Rough cost of the references stage per frame on 2 cores (33 s for 114 frames), for the
estimate shown while an upload is prepared."""
_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ToolsConfig:
    """Limits and places the tools use (defaults: the shipped assets, 20 MB uploads)."""

    upload: UploadConfig = UploadConfig()
    mp4: VideoConfig = VideoConfig()
    gif: VideoConfig = VideoConfig(width=320, height=240, max_frames=150)
    """GIFs are ~8x larger than MP4 per frame: smaller and shorter."""
    experts_work_dir: Path = DEFAULT_REFERENCES_WORK.parent / "experts"
    nominal_dir: Path = DEFAULT_EXPERTS_SUMMARY.parent / "experts"
    colours: ErrorColourScale = field(default_factory=ErrorColourScale)


@dataclass(frozen=True)
class ImportedClip:
    """An upload, made ready and imitated once: picking it again replays ``rollout``."""

    reference: "ReferenceTrajectory"
    rollout: Rollout


class Host(Protocol):
    """What the tools read from their tab (``ViewerSession``)."""

    rollout: Rollout | None
    reference: "ReferenceTrajectory | None"
    browser: "ClipBrowser"
    scene: HumanoidScene

    @property
    def frame_index(self) -> int: ...


class SessionTools:
    """Import, export, expert and error colours of one tab (see the module docstring)."""

    def __init__(
        self,
        *,
        host: Host,
        target: viser.ClientHandle | viser.ViserServer,
        lock: threading.RLock,
        body: Humanoid,
        node_prefix: str,
        model: "ModelService | None",
        report: Callable[[str], None],
        config: ToolsConfig = ToolsConfig(),
    ) -> None:
        self._host = host
        self._target = target
        self._lock = lock
        self._model = model
        self._report = report
        self.config = config
        self.imported: dict[str, ImportedClip] = {}
        """{clip name: upload} of this tab, in memory only (the library file is not touched)."""
        self.last_download: tuple[str, bytes] | None = None
        """(file name, bytes) of the last export sent (also kept for tests and scripts)."""
        self._importing: str | None = None
        self._exporting = False
        self._expert_runs: dict[str, "ExpertRun"] = {}
        self._expert_clip: str | None = None  # the clip whose expert availability is shown
        self._experts_known: dict[str, bool] = {}
        self._jobs: list[threading.Thread] = []
        self._posed: tuple[Rollout, int] | None = None

        gui = target.gui
        self.import_panel: ImportPanel | None = None
        if model is not None:
            self.import_panel = ImportPanel(
                gui, on_upload=self.upload, max_megabytes=config.upload.max_bytes / MIB,
                max_duration_s=config.upload.max_duration_s,
            )
        self.export_panel = ExportPanel(gui, on_video=self.export_video, on_data=self.export_data)
        self.expert: ExpertView | None = None
        self.colour: viser.GuiCheckboxHandle | None = None
        self.colouring: BodyColouring | None = None
        if model is not None:
            with gui.add_folder("Compare"):
                self.colour = gui.add_checkbox(COLOUR_LABEL, initial_value=False, hint=legend_markdown(config.colours))
                self.legend = gui.add_markdown("")
                self.expert = ExpertView(gui, target.scene, body.model,
                                         root_body_id=body.root_body_id, prefix=node_prefix)
            self.colouring = BodyColouring(host.scene, body.model, config.colours)
            self.colour.on_update(lambda _event: self._repose())
            self.expert.checkbox.on_update(lambda _event: self._expert_toggled())

    # --- called by the tab ------------------------------------------------------------------

    def imported_clip(self, name: str) -> ImportedClip | None:
        """The upload named ``name``, or None for a library clip."""
        with self._lock:
            return self.imported.get(name)

    def pose(self, rollout: Rollout, frame: int) -> None:
        """Follow the tab's pose: error colours of the shown body, the expert's body. Called
        under the tab's lock whenever the tab poses its nodes."""
        self._posed = (rollout, frame)
        self._update_expert_availability(rollout)
        if self.colouring is not None and self.colour is not None:
            ghost = rollout.ghost_qpos(frame)
            if self.colour.value and ghost is not None and rollout.simulated:
                self.colouring.apply(rollout.body_qpos(frame), ghost)
                worst = float(self.colouring.errors_cm.max()) if self.colouring.errors_cm is not None else 0.0
                text = f"{legend_markdown(self.config.colours)}; worst body now {worst:.0f} cm"
                if self.legend.content != text:  # whole cm: not a GUI message every frame
                    self.legend.content = text
            else:
                self.colouring.restore()
                if self.legend.content:
                    self.legend.content = ""
        if self.expert is not None:
            run = self.expert.run
            if run is not None and (run.clip != rollout.name or rollout.source not in (ONE_SHOT, OPTIMISED)):
                self.expert.hide()  # another clip (or a splice) now plays
            self.expert.pose(frame)

    def wait(self, timeout_s: float = 60.0) -> bool:
        """Block until this tab's exports are done (imports and expert runs: ``ViewerSession.wait``
        does not see them; they run on the model's workers and finish on their own)."""
        for job in list(self._jobs):
            job.join(timeout_s)
        return not any(job.is_alive() for job in self._jobs)

    # --- import -------------------------------------------------------------------------------

    def upload(self, name: str, content: bytes) -> None:
        """Import an uploaded file on a model worker: parse and retarget, prepare as a library
        clip, imitate one-shot; then add it to this tab's clip list and play it."""
        model, panel = self._model, self.import_panel
        if model is None or panel is None:
            self._report("importing a clip needs the trained model (start the app with --model)")
            return
        with self._lock:
            if self._importing is not None:
                self._report(f"{name}: still importing {self._importing}; try again when it is done")
                return
            self._importing = name
        panel.show_stage(f"Received {name} ({len(content) / 1024:.0f} KB); reading it…", 0.02)
        try:
            model.submit(self._import_job, name, content)
        except RuntimeError as error:  # the app is stopping
            self._import_failed(f"{name}: {error}")

    def _import_job(self, name: str, content: bytes) -> None:
        from npmp_studio.analysis.imported import one_shot_reference, prepare_reference
        from npmp_studio.clips.upload import import_upload

        model, panel = self._model, self.import_panel
        assert model is not None and panel is not None
        try:
            panel.show_stage(f"Parsing and retargeting {name}…", 0.05)
            clip = import_upload(name, content, self.config.upload)
            estimate_s = _PREPARE_S_PER_FRAME * clip.num_frames
            panel.show_stage(
                f"Making {clip.name} physically consistent ({clip.num_frames} frames, about {estimate_s:.0f} s)…", 0.2
            )
            ready = prepare_reference(clip)
            panel.show_stage(f"Imitating {clip.name} with the NPMP…", 0.85)
            latents, run = one_shot_reference(model.session.model, ready)
            rollout = Rollout.from_imitation(ready, run, latents, source=ONE_SHOT, expert_return=None)
        except (ClipImportError, ValueError) as error:  # the file's fault: say what is wrong
            self._import_failed(str(error) if str(error).startswith(name) else f"{name}: {error}")
            return
        except Exception as error:  # never a dead page: a notification names the file
            _log.exception("importing %s failed", name)
            self._import_failed(f"{name}: {type(error).__name__}: {error}")
            return
        with self._lock:
            self.imported[ready.name] = ImportedClip(ready, rollout)
        survived = f"{run.survived_steps} of {run.clip_steps} steps"
        panel.show_done(ready, f"Imported **{ready.name}** from {clip.info.source}: the NPMP survived {survived}.")
        try:
            self._host.browser.add(ready.info, select=True)  # picks it: the tab plays the upload
        finally:
            # Only now is the import over: the pick above has queued the upload's playback, so
            # whoever waits for the import and then for the tab's jobs sees the upload play.
            with self._lock:
                self._importing = None

    def _import_failed(self, message: str) -> None:
        with self._lock:
            self._importing = None
        if self.import_panel is not None:
            self.import_panel.show_failed(message)
        self._report(f"Import failed: {message}")

    # --- export -------------------------------------------------------------------------------

    def export_data(self) -> None:
        """Send the rollout on screen as ``.npz`` (qpos, rewards, latents, clip, model id)."""
        rollout = self._host.rollout
        if rollout is None:
            self._report("nothing to export yet: the clip is still simulating")
            return
        model_id = "" if self._model is None else self._model.session.model_id
        self._send(export_name(rollout, "npz"), rollout_npz(rollout, model_id=model_id))
        self.export_panel.show_done(f"Sent {export_name(rollout, 'npz')}")

    def export_video(self, fmt: str) -> None:
        """Render the rollout on screen to ``fmt`` ("mp4" or "gif") off the UI thread, then send it."""
        rollout = self._host.rollout
        if rollout is None:
            self._report("nothing to export yet: the clip is still simulating")
            return
        with self._lock:
            if self._exporting:
                self._report("a video is already being rendered")
                return
            self._exporting = True
        config = self.config.gif if fmt == "gif" else self.config.mp4
        name = export_name(rollout, fmt)
        self.export_panel.show_progress(f"Rendering {name}…", 0.0)

        def progress(done: int, total: int) -> None:
            self.export_panel.show_progress(f"Rendering {name}: frame {done} of {total}", done / max(total, 1))

        def job() -> None:
            try:
                data = render_video(rollout.qpos, rollout.ghost, rollout.dt_s, fmt, config, progress)
            except Exception as error:
                _log.exception("rendering %s failed", name)
                self.export_panel.show_failed(f"{name}: {error}")
                self._report(f"Export of {name} failed: {error}")
            else:
                self._send(name, data)
                self.export_panel.show_done(f"Sent {name} ({human_size(len(data))})")
            finally:
                with self._lock:
                    self._exporting = False

        thread = threading.Thread(target=job, name="studio-export", daemon=True)
        self._jobs = [j for j in self._jobs if j.is_alive()] + [thread]
        thread.start()

    def _send(self, name: str, data: bytes) -> None:
        self.last_download = (name, data)
        send = getattr(self._target, "send_file_download", None)
        if send is not None:
            send(name, data, save_immediately=True)

    # --- expert and colours -----------------------------------------------------------------

    def _has_expert(self, clip: str) -> bool:
        from npmp_studio.analysis.expert_rollout import has_expert

        if clip not in self._experts_known:
            working = self._model is not None and self._model.session.has_working_expert(clip)
            self._experts_known[clip] = clip not in self.imported and working and has_expert(
                clip, work_dir=self.config.experts_work_dir, nominal_dir=self.config.nominal_dir
            )
        return self._experts_known[clip]

    def _update_expert_availability(self, rollout: Rollout) -> None:
        if self.expert is None or rollout.name == self._expert_clip:
            return
        self._expert_clip = rollout.name
        available = rollout.source in (ONE_SHOT, OPTIMISED) and self._has_expert(rollout.name)
        self.expert.set_available(available, rollout.name)
        if available and self.expert.checkbox.value:
            self._start_expert(rollout.name)

    def _expert_toggled(self) -> None:
        with self._lock:
            if self.expert is None:
                return
            rollout = self._host.rollout
            if not self.expert.checkbox.value:
                self.expert.hide()
                self.expert.status.content = ""
                return
            if rollout is not None and self._has_expert(rollout.name):
                self._start_expert(rollout.name)

    def _start_expert(self, clip: str) -> None:
        """Show ``clip``'s expert: at once when simulated before, else on a model worker."""
        assert self.expert is not None and self._model is not None
        cached = self._expert_runs.get(clip)
        if cached is not None:
            self.expert.show(cached)
            self._repose()
            return
        work = self.config.experts_work_dir
        note = "" if (work / "feedback" / f"{clip}.npz").is_file() else "(fitting its gains along the nominal: ~0.15 s a step)"
        self.expert.show_pending(clip, note)
        model = self._model

        def job() -> None:
            from npmp_studio.analysis.expert_rollout import find_expert, simulate_expert

            try:
                expert, source = find_expert(clip, work_dir=work, nominal_dir=self.config.nominal_dir)
                run = simulate_expert(model.reference(clip), expert, gains_source=source)
            except Exception as error:
                _log.exception("the expert of %s failed", clip)
                self._report(f"Expert of {clip}: {error}")
                return
            with self._lock:
                self._expert_runs[clip] = run
                current = self._host.rollout
                if self.expert is not None and self.expert.checkbox.value and current is not None and current.name == clip:
                    self.expert.show(run)
                    self._repose()

        try:
            model.submit(job)
        except RuntimeError as error:
            self._report(f"Expert of {clip}: {error}")

    def _repose(self) -> None:
        """Redo ``pose`` at the frame on screen (a checkbox changed, an expert arrived)."""
        with self._lock:
            rollout = self._host.rollout
            if rollout is not None:
                with self._target.atomic():
                    self.pose(rollout, self._host.frame_index)
