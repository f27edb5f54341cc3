"""One tab of the app: its humanoid nodes and panels, and what it plays.

Without a model the tab plays the kinematic reference. With one (a :class:`ModelService`) it
plays the humanoid simulated by the NPMP beside a translucent ghost of the reference, with its
scores, the latent map, latent optimisation and splicing; the long work runs on the service's
worker threads and its result is applied under the tab's lock when it arrives.

Usage::

    session = ViewerSession(client, body=body, clips=clips,
                            categories=categories, references=studio.reference, model=service)
    session.pick("cmu_002_01")     # returns at once; the simulation plays when it arrives
    session.tick(1.0 / 30.0)       # the app's clock, each period
"""

from __future__ import annotations

import concurrent.futures
import logging
import threading
import time
from typing import Callable, TypeVar

import numpy as np
import viser

from npmp_studio.app.camera import FollowCamera
from npmp_studio.app.clip_browser import ClipBrowser
from npmp_studio.app.contact_plot import ContactTimeline, physics_summary
from npmp_studio.app.drive_panel import DrivePanel
from npmp_studio.analysis.optimise import OptimisationCancelled
from npmp_studio.app.imitation_panel import ImitationPanel
from npmp_studio.app.latent_view import LatentMapView, category_colours
from npmp_studio.app.model_service import ModelService, OptimiseOutcome
from npmp_studio.app.playback import Playback
from npmp_studio.app.rollout import ONE_SHOT, OPTIMISED, SPLICE, Rollout
from npmp_studio.app.scene import HUMANOID_NODE, HumanoidScene
from npmp_studio.app.session_tools import SessionTools
from npmp_studio.app.splice_panel import SplicePanel
from npmp_studio.app.transport import TransportPanel
from npmp_studio.clips.trajectory import ClipInfo, ReferenceTrajectory
from npmp_studio.facade import DEFAULT_HL_POLICIES
from npmp_studio.humanoid import Humanoid

TITLE = "Reference (kinematic) motion — not simulated"
"""The heading without a model: the body plays the reference itself."""
MODEL_TITLE = "Simulated humanoid (NPMP) beside its reference ghost"
"""The heading with a model: the body is simulated in MuJoCo, driven by the NPMP's decoder."""
GHOST_SUFFIX = "_ghost"
"""Scene folder of the ghost's nodes: the body's folder with this suffix."""
GHOST_COLOUR = (90, 160, 255)
GHOST_OPACITY = 0.3
_NOTIFICATION_S = 10.0

T = TypeVar("T")
_log = logging.getLogger(__name__)


class ViewerSession:
    """One tab: its humanoid nodes, clip browser, transport and follow camera, and with a model
    its reference ghost, imitation, latent map and splice panels.

    ``target`` is a ``viser.ClientHandle`` (one tab) or the ``viser.ViserServer`` itself (all
    tabs; handy in tests that need no browser). Sessions sharing a target need their own
    ``node_prefix`` (scene-tree folder of the humanoid's nodes).

    With a model, picking a clip returns at once and the simulation arrives from a worker
    thread; ``wait()`` blocks until this tab's jobs are done (for tests and scripts).
    """

    def __init__(
        self,
        target: viser.ClientHandle | viser.ViserServer,
        *,
        body: Humanoid,
        clips: list[ClipInfo],
        categories: list[str],
        references: Callable[[str], ReferenceTrajectory],
        node_prefix: str = HUMANOID_NODE,
        model: ModelService | None = None,
        contacts: Callable[[str], "np.ndarray | None"] | None = None,
    ) -> None:
        self._target = target
        self._body = body
        self._references = references
        self._model = model
        self._lock = threading.RLock()
        self.reference: ReferenceTrajectory | None = None
        """The clip picked; None before any pick (an empty library)."""
        self.rollout: Rollout | None = None
        """What plays now: the reference itself, or a simulated run (None while simulating)."""
        self.rollouts: dict[str, Rollout] = {}
        """{source: run} that the Rollout dropdown offers: one-shot, optimised, splice."""
        self.playback = Playback()
        self.last_error: str | None = None
        """The last failure reported to the user (also shown as a notification)."""
        self._shown: tuple[Rollout, int, bool] | None = None
        """(rollout, frame index, ghost shown) on the nodes now."""
        self._closed = False
        self._generation = 0  # bumped by every pick: a simulation that arrives late is dropped
        self._optimising: str | None = None
        self._splicing = False
        self._cancel_optimise = threading.Event()
        self._seek_on_arrival: tuple[str, int] | None = None
        """(clip, control step) to start from when that clip's run arrives (a map click)."""
        self._jobs: list[concurrent.futures.Future[None]] = []

        gui = target.gui
        gui.add_markdown(f"### {MODEL_TITLE if model is not None else TITLE}")
        self.browser = ClipBrowser(gui, clips, categories, on_pick=self.pick)
        self.transport = TransportPanel(gui, self.playback)
        self._contacts = contacts
        self.contact_timeline = ContactTimeline(gui)
        """The picked clip's stance/flight labels (the references library's)."""
        with gui.add_folder("View"):
            self.follow = FollowCamera(gui, getattr(target, "camera", None))
        self.scene = HumanoidScene(
            target.scene, body.model, root_body_id=body.root_body_id, prefix=node_prefix
        )
        """The body shown: simulated with a model, else the reference."""
        self.scene.set_qpos(body.standing_qpos())
        self.ghost: HumanoidScene | None = None
        self.imitation: ImitationPanel | None = None
        self.latent_view: LatentMapView | None = None
        self.splice: SplicePanel | None = None
        if model is not None:
            self.ghost = HumanoidScene(
                target.scene, body.model, root_body_id=body.root_body_id,
                prefix=node_prefix + GHOST_SUFFIX, color=GHOST_COLOUR, opacity=GHOST_OPACITY,
            )
            self.ghost.set_visible(False)
            self.imitation = ImitationPanel(
                gui, on_optimise=self.optimise, on_source=self.play_source, on_cancel=self.cancel_optimise
            )
            self.latent_view = LatentMapView(
                target.scene, gui, categories=model.categories, prefix=node_prefix + "_latent_map",
                on_pick=self.jump,
            )
            colours = category_colours(model.categories)
            self.splice = SplicePanel(
                gui, target.scene, current_clip=self._current_clip, current_step=self._current_step,
                on_run=self.run_splice, on_error=self._report,
                colour_of=lambda clip: colours.get(model.categories.get(clip, ""), (127, 127, 127)),
                board_prefix=node_prefix + "_splice_board",
            )
        self.drive: DrivePanel | None = None
        """The drive mode: a high-level policy steers its own humanoid live (with a model)."""
        if model is not None and self.latent_view is not None:
            self.drive = DrivePanel(
                target, body=body, policies=DEFAULT_HL_POLICIES, on_latent=self.latent_view.set_marker,
                on_start=self._drive_started, on_error=self._report, node_prefix=node_prefix + "_drive",
            )
        self.tools = SessionTools(
            host=self, target=target, lock=self._lock, body=body, node_prefix=node_prefix,
            model=model, report=self._report,
        )
        """Import, export, the expert's humanoid and error colours (``session_tools.py``)."""
        if clips:
            self.pick(self.browser.clip.value, play=False)

    # --- picking and playing ----------------------------------------------------------------

    def pick(self, name: str, *, play: bool = True) -> None:
        """Show clip ``name`` from its first frame, playing unless ``play`` is False.

        With a model the simulation runs on a worker; its rollout plays when it arrives.
        """
        imported = self.tools.imported_clip(name)  # an upload of this tab: not in the library
        reference = imported.reference if imported is not None else self._references(name)
        with self._lock:
            if self._seek_on_arrival is not None and self._seek_on_arrival[0] != name:
                self._seek_on_arrival = None  # the user picked another clip since the map click
            self.reference = reference
            self.browser.show(reference)
            labels = self._contacts(name) if self._contacts is not None and imported is None else None
            notes = getattr(reference.info.report, "notes", None) or {}
            physics = physics_summary(name, notes.get("references")) if labels is not None else ""
            self.contact_timeline.show(labels, reference.dt_s, physics)
            self._generation += 1
            generation = self._generation
            if self._model is None:
                self._load(Rollout.kinematic(reference), play=play)
            else:
                assert self.imitation is not None
                self.imitation.show_pending(name)
        if self._model is None:
            self.tick(0.0)
            return
        model = self._model
        self._start(
            f"Simulating {name}",
            (lambda: imported.rollout) if imported is not None else (lambda: model.one_shot(name)),
            lambda rollout: self._one_shot_arrived(generation, rollout, play),
            wanted=lambda: generation == self._generation,  # typing in Search picks many clips
        )

    def play_source(self, source: str) -> None:
        """Play the run of ``source`` (ONE_SHOT, OPTIMISED or SPLICE) from its start."""
        with self._lock:
            rollout = self.rollouts.get(source)
            if rollout is not None:
                self._load(rollout, play=True)
        self.tick(0.0)

    def jump(self, clip: str, step: int) -> None:
        """Play ``clip`` from control step ``step`` (a click on the latent map): seek if it is
        playing, else pick it and start there when its run arrives."""
        with self._lock:
            rollout = self.rollout
            if rollout is not None and rollout.name == clip and rollout.source != SPLICE:
                self.playback.seek(step * rollout.dt_s)
                self.playback.playing = True
                self._shown = None
            else:
                self._seek_on_arrival = (clip, step)
                rollout = None
        if rollout is not None:
            self.tick(0.0)
        elif clip in self.browser.clip.options and clip != self.browser.clip.value:
            self.browser.clip.value = clip  # picks it, and the dropdown shows it
        else:
            self.pick(clip)

    def cancel_optimise(self) -> None:
        """Stop the optimisation running now, at its next Adam step."""
        with self._lock:
            if self._optimising is not None and self.imitation is not None:
                self._cancel_optimise.set()
                self.imitation.show_cancelling()

    def optimise(self) -> None:
        """Optimise the current clip's latents on a worker, then play the optimised run."""
        model = self._model
        with self._lock:
            if model is None or self.reference is None or self.imitation is None:
                return
            if self._optimising is not None:
                self._report(f"already optimising {self._optimising}")
                return
            clip = self._optimising = self.reference.name
            self._cancel_optimise.clear()
            self.imitation.show_optimising(clip)
        imitation = self.imitation

        def compute() -> OptimiseOutcome | None:
            try:
                return model.optimise(
                    clip, should_stop=self._cancel_optimise.is_set,
                    progress=lambda done, total: imitation.show_progress(done, total),
                )
            except OptimisationCancelled:
                return None

        def failed() -> None:
            self._optimising = None
            if self.imitation is not None:
                self.imitation.show_comparison(None)

        self._start(f"Optimising {clip}", compute, self._optimised_arrived, failed)

    def run_splice(self, specs: list[str], window: int) -> None:
        """Run the splice ``specs`` ("clip:start-end") with a transition ``window`` on a worker."""
        model = self._model
        with self._lock:
            if model is None or self.splice is None or self._splicing:
                return
            self._splicing = True
            self.splice.show_running()

        def failed() -> None:
            self._splicing = False
            if self.splice is not None:
                self.splice.show_result(None)

        self._start("Splice", lambda: model.splice(specs, window), self._splice_arrived, failed)

    def wait(self, timeout_s: float = 60.0) -> bool:
        """Block until this tab's jobs are done; False if some still run after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                pending = [job for job in self._jobs if not job.done()]
            if not pending:
                return True
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            concurrent.futures.wait(pending, timeout=left)

    def tick(self, wall_dt_s: float) -> None:
        """Advance playback by ``wall_dt_s`` s of wall time; repose the nodes if the frame moved."""
        with self._lock:
            rollout = self.rollout
            if rollout is None or self._closed:
                return
            self.playback.advance(wall_dt_s)
            frame = self.playback.frame_index
            ghost_on = self.imitation is not None and bool(self.imitation.ghost.value)
            if self._shown != (rollout, frame, ghost_on):
                with self._target.atomic():
                    self._pose(rollout, frame, ghost_on)
                self._shown = (rollout, frame, ghost_on)
            self.transport.refresh()
            driving = self.drive is not None and self.drive.running
            root = self.drive.humanoid.root_position if driving else self.scene.root_position
            self.follow.update(root)
            if self.imitation is not None:
                self.imitation.show_frame(rollout, frame, playing=self.playback.playing)
            if self.latent_view is not None and self._model is not None:
                self.latent_view.refresh(self._model.latent_map(), anchor=root)

    def close(self) -> None:
        """Stop updating (the tab went away); waits for a tick in progress."""
        with self._lock:
            self._closed = True
        if self.drive is not None:
            self.drive.stop()

    def _drive_started(self) -> None:
        """Driving takes the stage: the clip's playback pauses (its marker gives way)."""
        with self._lock:
            self.playback.playing = False
            self.transport.refresh()

    @property
    def frame_index(self) -> int:
        """Frame of the current rollout on the nodes now."""
        return self.playback.frame_index

    # --- internals (called with the lock held unless said otherwise) -------------------------

    def _pose(self, rollout: Rollout, frame: int, ghost_on: bool) -> None:
        self.scene.set_qpos(rollout.body_qpos(frame))
        if self.ghost is not None:
            ghost = rollout.ghost_qpos(frame) if ghost_on else None
            self.ghost.set_visible(ghost is not None)
            if ghost is not None:
                self.ghost.set_qpos(ghost)
        if self.latent_view is not None:
            index = rollout.latent_index(frame)
            self.latent_view.set_marker(None if index is None else rollout.latents[index])
        self.tools.pose(rollout, frame)

    def _load(self, rollout: Rollout, *, play: bool) -> None:
        self.rollout = rollout
        self.playback.load(num_frames=rollout.num_frames, dt_s=rollout.dt_s)
        self.playback.playing = play
        if self._seek_on_arrival is not None and self._seek_on_arrival[0] == rollout.name:
            self.playback.seek(self._seek_on_arrival[1] * rollout.dt_s)
            self.playback.playing = True
            self._seek_on_arrival = None
        self._shown = None
        self.transport.load(duration_s=self.playback.duration_s, dt_s=rollout.dt_s)
        if self.imitation is not None and rollout.simulated:
            self.imitation.show_rollout(rollout)
            self.imitation.show_sources(list(self.rollouts), rollout.source)
        if self.latent_view is not None:
            clip_run = self.rollouts.get(ONE_SHOT)
            optimised = self.rollouts.get(OPTIMISED)
            if rollout.source == SPLICE:  # the splice's own latents, bold
                self.latent_view.set_tracks(chosen=rollout.latents, optimised=None)
            else:
                self.latent_view.set_tracks(
                    chosen=None if clip_run is None else clip_run.latents,
                    optimised=None if optimised is None else optimised.latents,
                )

    def _one_shot_arrived(self, generation: int, rollout: Rollout, play: bool) -> None:
        if generation != self._generation:
            return  # the user picked another clip meanwhile
        assert self._model is not None and self.imitation is not None and self.splice is not None
        runs = {ONE_SHOT: rollout}
        outcome = self._model.optimised(rollout.name)
        if outcome is not None:
            runs[OPTIMISED] = outcome.rollout
        if SPLICE in self.rollouts:
            runs[SPLICE] = self.rollouts[SPLICE]
        self.rollouts = runs
        if self._optimising is None:
            self.imitation.show_comparison(outcome)
        self.splice.suggest(rollout.total_steps or 1)
        self._load(rollout, play=play)

    def _optimised_arrived(self, outcome: OptimiseOutcome | None) -> None:
        assert self.imitation is not None
        self._optimising = None
        if outcome is None:  # cancelled
            self.imitation.show_comparison(None, note="Optimisation cancelled.")
            return
        current = self.rollouts.get(ONE_SHOT)
        if current is None or current.name != outcome.result["clip"]:
            self.imitation.show_comparison(None)  # the user moved on; the result stays cached
            return
        self.rollouts[OPTIMISED] = outcome.rollout
        self.imitation.show_comparison(outcome)
        self._load(outcome.rollout, play=True)

    def _splice_arrived(self, rollout: Rollout) -> None:
        assert self.splice is not None
        self._splicing = False
        self.rollouts[SPLICE] = rollout
        self.splice.show_result(rollout)
        self._load(rollout, play=True)

    def _current_clip(self) -> str | None:
        return None if self.reference is None else self.reference.name

    def _current_step(self) -> int | None:
        """Control step of the current clip on show (None while a splice or nothing plays)."""
        with self._lock:
            rollout = self.rollout
            if rollout is None or self.reference is None or rollout.name != self.reference.name:
                return None
            return self.playback.frame_index

    def _start(
        self,
        what: str,
        compute: Callable[[], T],
        apply: Callable[[T], None],
        failed: Callable[[], None] | None = None,
        *,
        wanted: Callable[[], bool] = lambda: True,
    ) -> None:
        """Run ``compute`` on a model worker, then ``apply`` its value under the lock; a failure
        calls ``failed`` and becomes a notification (never an exception in the UI). A job no
        longer ``wanted`` when a worker takes it up (the user moved on) is skipped."""
        assert self._model is not None

        def job() -> None:
            if not wanted() or self._closed:
                return
            try:
                value = compute()
            except Exception as error:
                if not isinstance(error, ValueError):  # a ValueError is the user's input
                    _log.exception("%s failed", what)
                with self._lock:
                    if failed is not None:
                        failed()
                self._report(f"{what}: {error}")
                return
            with self._lock:
                if self._closed:
                    return
                apply(value)
            self.tick(0.0)

        try:
            future = self._model.submit(job)
        except RuntimeError as error:  # the app is stopping
            self._report(f"{what}: {error}")
            return
        with self._lock:
            self._jobs = [j for j in self._jobs if not j.done()] + [future]

    def _report(self, message: str) -> None:
        """Tell the user (a notification in a browser tab) and keep it in ``last_error``."""
        self.last_error = message
        notify = getattr(self._target, "add_notification", None)
        if notify is not None and not self._closed:
            try:
                notify("NPMP Studio", message, color="red", auto_close_seconds=_NOTIFICATION_S)
            except Exception:  # the tab may have gone
                _log.debug("could not notify a tab", exc_info=True)
