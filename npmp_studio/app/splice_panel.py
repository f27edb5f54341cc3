"""The splice panel: mark segments ``clip:start-end`` (control steps) on the clip being shown,
collect them in a palette, drag them onto the splice timeline in the scene, and run the
timeline in physics with a transition window between segments.

The drag and drop is the board's (:mod:`splice_board` decides, :mod:`splice_board_view` draws);
the GUI holds the inputs, a text listing of the timeline with Up/Down/Remove as a fallback to
dragging, and the Run button. Running is the viewer's job (``on_run``).

Usage::

    panel = SplicePanel(client.gui, client.scene, current_clip=lambda: session.reference.name,
                        current_step=lambda: session.frame_index, on_run=run_splice,
                        on_error=report)            # on_run(["clip:0-60", ...], window)
    panel.add_to_palette("cmu_002_01", 0, 60)       # what "Add to palette" does
    panel.add("cmu_002_01", 0, 60)                  # straight onto the timeline
    panel.specs                                      # ["cmu_002_01:0-60"]
"""

from __future__ import annotations

import threading
from typing import Callable

import viser

from npmp_studio.analysis.splice import Segment
from npmp_studio.app.rollout import Rollout
from npmp_studio.app.splice_board import DropOutcome, Item, SpliceBoard, UnknownItem
from npmp_studio.app.splice_board_view import BOARD_NODE, SpliceBoardView

RUN_LABEL = "Run splice"
ADD_LABEL = "Add to palette"
MARK_START, MARK_END = "Mark start", "Mark end"
NO_SEGMENT = "(no segment)"
EMPTY_TIMELINE = "Timeline empty: drag a palette segment onto the strip."
_DEFAULT_END = 60
"""Steps of a new segment by default (1.8 s at 0.03 s per step)."""


class SplicePanel:
    """Segment inputs, the board (palette and timeline), the transition window and Run."""

    def __init__(
        self,
        gui: viser.GuiApi,
        scene: viser.SceneApi | None = None,
        *,
        current_clip: Callable[[], str | None],
        on_run: Callable[[list[str], int], None],
        on_error: Callable[[str], None],
        current_step: Callable[[], int | None] = lambda: None,
        colour_of: Callable[[str], tuple[int, int, int]] | None = None,
        board_prefix: str = BOARD_NODE,
    ) -> None:
        self._current_clip = current_clip
        self._current_step = current_step
        self._on_run = on_run
        self._on_error = on_error
        self._lock = threading.RLock()  # GUI callbacks come on threads, drops on the event loop
        self.board = SpliceBoard()
        self.last_drop: DropOutcome | None = None
        with gui.add_folder("Splice", expand_by_default=False):
            self.start = gui.add_number("Start step", 0, min=0, step=1)
            self.end = gui.add_number("End step", _DEFAULT_END, min=1, step=1)
            self.mark = gui.add_button_group(
                "Scrub position", (MARK_START, MARK_END), hint="Take the step being shown"
            )
            self.add_button = gui.add_button(ADD_LABEL, icon=viser.Icon.PLUS)
            gui.add_markdown(
                "Drag a palette box (in the scene) onto the splice timeline; drag timeline boxes "
                "to reorder, off the strip to remove."
            )
            self.listing = gui.add_markdown(EMPTY_TIMELINE)
            self.chosen = gui.add_dropdown("Segment", (NO_SEGMENT,))
            self.actions = gui.add_button_group("Move", ("Up", "Down", "Remove"))
            self.window = gui.add_number("Transition window (steps)", 0, min=0, max=60, step=1)
            self.run = gui.add_button(RUN_LABEL, icon=viser.Icon.PLAYER_PLAY)
            self.result = gui.add_markdown("")
        self.view: SpliceBoardView | None = None
        if scene is not None:
            kwargs = {} if colour_of is None else {"colour_of": colour_of}
            self.view = SpliceBoardView(scene, on_drop=self.dropped, prefix=board_prefix, **kwargs)
        self.mark.on_click(lambda event: self._mark(str(event.target.value)))
        self.add_button.on_click(lambda _event: self._add_current())
        self.actions.on_click(lambda event: self._act(str(event.target.value)))
        self.window.on_update(lambda _event: self._refresh())
        self.run.on_click(lambda _event: self._on_run(self.specs, int(self.window.value)))

    @property
    def specs(self) -> list[str]:
        """The timeline as ``clip:start-end`` strings, in order."""
        with self._lock:
            return self.board.specs

    @property
    def segments(self) -> list[Segment]:
        with self._lock:
            return [item.segment for item in self.board.timeline]

    def suggest(self, steps: int) -> None:
        """Bound the inputs by the current clip's ``steps`` control steps."""
        self.end.max = steps
        self.start.max = max(steps - 1, 0)
        if self.end.value > steps:
            self.end.value = steps

    def add_to_palette(self, clip: str, start: int, end: int) -> Item:
        """Put ``clip``'s steps ``[start, end)`` in the palette; ValueError unless 0 <= start < end."""
        with self._lock:
            item = self.board.add_to_palette(Segment(clip, int(start), int(end)))
            self._refresh()
            return item

    def add(self, clip: str, start: int, end: int) -> None:
        """Append ``clip``'s steps ``[start, end)`` to the timeline; ValueError unless 0 <= start < end."""
        with self._lock:
            self.board.append(Segment(clip, int(start), int(end)))
            self._refresh(len(self.board.timeline) - 1)

    def remove(self, index: int) -> None:
        with self._lock:
            self.board.remove(index)
            self._refresh(min(index, len(self.board.timeline) - 1))

    def move(self, index: int, offset: int) -> None:
        """Move timeline segment ``index`` by ``offset`` places (clamped to the list)."""
        with self._lock:
            self._refresh(self.board.move(index, offset))

    def dropped(self, uid: int, u: float, v: float) -> None:
        """The board view's report: box ``uid`` let go at ``(u, v)`` (m, board-local)."""
        with self._lock:
            try:
                self.last_drop = self.board.drop(uid, u, v, window=int(self.window.value))
            except UnknownItem:
                self.last_drop = None  # removed meanwhile: nothing to do but redraw
            self._refresh()

    def show_running(self) -> None:
        self.run.disabled = True
        self.result.content = "Running the splice in physics…"

    def show_result(self, rollout: Rollout | None) -> None:
        self.run.disabled = False
        if rollout is None:
            self.result.content = ""
            return
        verdict = "stayed up" if not rollout.failed else "fell"
        self.result.content = (
            f"**{verdict.capitalize()}**: survived {rollout.survived_steps} of "
            f"{rollout.total_steps} steps"
        )

    def _mark(self, which: str) -> None:
        step = self._current_step()
        if step is None:
            self._on_error("no clip of the library is playing to mark a step of")
            return
        target = self.start if which == MARK_START else self.end
        if target.max is not None:
            step = min(step, int(target.max))
        target.value = max(int(step), int(target.min or 0))

    def _add_current(self) -> None:
        clip = self._current_clip()
        if clip is None:
            self._on_error("no clip is shown to take a segment from")
            return
        try:
            self.add_to_palette(clip, int(self.start.value), int(self.end.value))
        except ValueError as error:
            self._on_error(str(error))

    def _act(self, action: str) -> None:
        index = self._chosen_index()
        if index is None:
            self._on_error("pick a segment first")
            return
        if action == "Remove":
            self.remove(index)
        else:
            self.move(index, -1 if action == "Up" else 1)

    def _chosen_index(self) -> int | None:
        value = str(self.chosen.value)
        if value == NO_SEGMENT:
            return None
        return int(value.split(".", 1)[0]) - 1

    def _refresh(self, chosen: int | None = None) -> None:
        with self._lock:
            if self.view is not None:
                self.view.render(self.board, window=int(self.window.value))
            labels = [f"{i + 1}. {spec}" for i, spec in enumerate(self.board.specs)]
            self.listing.content = "\n".join(labels) or EMPTY_TIMELINE  # an ordered list
            options = tuple(labels) or (NO_SEGMENT,)
            if tuple(self.chosen.options) != options:
                self.chosen.options = options
            if labels and chosen is not None:
                self.chosen.value = labels[chosen]
