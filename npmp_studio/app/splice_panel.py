"""The splice panel: a list of segments ``clip:start-end`` (control steps) taken from the clip
being shown, reordered or removed, joined by a transition window and run in physics.

The panel holds the list and the inputs; running is the viewer's job (``on_run``).

Usage::

    panel = SplicePanel(client.gui, current_clip=lambda: session.reference.name,
                        on_run=run_splice)          # on_run(["clip:0-60", ...], window)
    panel.add("cmu_002_01", 0, 60)
    panel.specs                                      # ["cmu_002_01:0-60"]
"""

from __future__ import annotations

from typing import Callable

import viser

from npmp_studio.analysis.splice import Segment
from npmp_studio.app.rollout import Rollout

RUN_LABEL = "Run splice"
NO_SEGMENT = "(no segment)"
_DEFAULT_END = 60
"""Steps of a new segment by default (1.8 s at 0.03 s per step)."""


class SplicePanel:
    """Segments, their order, the transition window, and the Run button."""

    def __init__(
        self,
        gui: viser.GuiApi,
        *,
        current_clip: Callable[[], str | None],
        on_run: Callable[[list[str], int], None],
        on_error: Callable[[str], None],
    ) -> None:
        self._current_clip = current_clip
        self._on_run = on_run
        self._on_error = on_error
        self.segments: list[Segment] = []
        with gui.add_folder("Splice", expand_by_default=False):
            self.start = gui.add_number("Start step", 0, min=0, step=1)
            self.end = gui.add_number("End step", _DEFAULT_END, min=1, step=1)
            self.add_button = gui.add_button("Add segment of this clip", icon=viser.Icon.PLUS)
            self.listing = gui.add_markdown("No segments yet.")
            self.chosen = gui.add_dropdown("Segment", (NO_SEGMENT,))
            self.actions = gui.add_button_group("Move", ("Up", "Down", "Remove"))
            self.window = gui.add_number("Transition window (steps)", 0, min=0, max=60, step=1)
            self.run = gui.add_button(RUN_LABEL, icon=viser.Icon.PLAYER_PLAY)
            self.result = gui.add_markdown("")
        self.add_button.on_click(lambda _event: self._add_current())
        self.actions.on_click(lambda event: self._act(str(event.target.value)))
        self.run.on_click(lambda _event: self._on_run(self.specs, int(self.window.value)))

    @property
    def specs(self) -> list[str]:
        """The segments as ``clip:start-end`` strings, in order."""
        return [f"{s.clip}:{s.start}-{s.end}" for s in self.segments]

    def suggest(self, steps: int) -> None:
        """Bound the inputs by the current clip's ``steps`` control steps."""
        self.end.max = steps
        self.start.max = max(steps - 1, 0)
        if self.end.value > steps:
            self.end.value = steps

    def add(self, clip: str, start: int, end: int) -> None:
        """Append ``clip``'s steps ``[start, end)``; ValueError unless 0 <= start < end."""
        if not 0 <= start < end:
            raise ValueError(f"a segment needs 0 <= start < end, got start {start} and end {end}")
        self.segments.append(Segment(clip, int(start), int(end)))
        self._refresh(len(self.segments) - 1)

    def remove(self, index: int) -> None:
        del self.segments[index]
        self._refresh(min(index, len(self.segments) - 1))

    def move(self, index: int, offset: int) -> None:
        """Move segment ``index`` by ``offset`` places (clamped to the list)."""
        target = min(max(index + offset, 0), len(self.segments) - 1)
        segment = self.segments.pop(index)
        self.segments.insert(target, segment)
        self._refresh(target)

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

    def _add_current(self) -> None:
        clip = self._current_clip()
        if clip is None:
            self._on_error("no clip is shown to take a segment from")
            return
        try:
            self.add(clip, int(self.start.value), int(self.end.value))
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

    def _refresh(self, chosen: int) -> None:
        labels = [f"{i + 1}. {spec}" for i, spec in enumerate(self.specs)]
        self.listing.content = "\n".join(labels) or "No segments yet."  # an ordered list
        self.chosen.options = tuple(labels) or (NO_SEGMENT,)
        if labels:
            self.chosen.value = labels[chosen]
