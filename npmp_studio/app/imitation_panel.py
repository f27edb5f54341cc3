"""The imitation panel: how well the NPMP tracks the clip, the tracking reward as it plays, which
rollout plays (one-shot, optimised, splice), and the "Optimise latents" button.

Usage::

    panel = ImitationPanel(client.gui, on_optimise=start_optimising, on_source=play_source)
    panel.show_rollout(rollout)              # scores of the rollout now playing
    panel.show_frame(rollout, frame)         # reward readout and trace, each tick
    panel.show_comparison(outcome)           # before / after of an optimisation
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np
import viser

from npmp_studio.app.model_service import OptimiseOutcome
from npmp_studio.app.rollout import FAILED_RELATIVE_RETURN, ONE_SHOT, Rollout

OPTIMISE_LABEL = "Optimise latents"
CANCEL_LABEL = "Cancel optimisation"
FAILED_MARK = "FAILED"
_REWARD_RANGE = (0.0, 1.05)
"""The tracking reward lies in [0, 1]; a little headroom keeps a perfect step in view."""
_PLOT_PERIOD_S = 0.2
"""Least time between reward-trace updates while playing (each sends the trace so far)."""


def _number(value: float | None, digits: int = 2) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def rollout_markdown(rollout: Rollout) -> str:
    """Scores of one simulated rollout: normalized length, relative return, failed or not."""
    steps = f"{rollout.survived_steps} of {rollout.total_steps} steps"
    lines = [f"**{rollout.name}** ({rollout.source}, simulated)", ""]
    lines.append(f"- Normalized length: {_number(rollout.normalized_length)} ({steps})")
    if rollout.relative_return is not None:
        lines.append(f"- Relative return: {_number(rollout.relative_return, 3)} (vs the expert)")
    elif rollout.rewards is not None:
        lines.append("- Relative return: n/a (no working expert for this clip)")
    if rollout.failed:
        why = (f"relative return under {FAILED_RELATIVE_RETURN}" if rollout.relative_return is not None
               else f"fell after {rollout.survived_steps} steps")
        lines.append(f"- **{FAILED_MARK}**: {why}")
    elif rollout.survived_steps is not None and rollout.survived_steps < (rollout.total_steps or 0):
        lines.append(f"- Fell after {rollout.survived_steps} steps")
    return "\n".join(lines)


def comparison_markdown(outcome: OptimiseOutcome) -> str:
    """Before (one-shot) and after (optimised) of one latent optimisation, as a table."""
    before, after = outcome.one_shot, outcome.rollout
    record = outcome.result
    how = f"fit to the {record['demonstration']}'s actions"
    if record.get("relabel_rounds"):
        kept = "its one-shot latents did best in physics and were kept" if record.get("kept") == "one-shot" else "the best in physics kept"
        how += f", then {record['relabel_rounds']} rounds relabelled by the expert's feedback law; {kept}"
    if record.get("search_returns"):
        how += f"; then {len(record['search_returns']) - 1} rounds of search in physics"
        if record.get("wide_search_returns"):
            how += f" and {len(record['wide_search_returns']) - 1} from further back before the fall"
        if record.get("kept") == "searched":
            how += " (its best kept)"
    return "\n".join([
        f"**Optimised {record['clip']}** in {record['seconds']:.1f} s ({how})",
        "",
        "| | before | after |",
        "|---|---|---|",
        f"| Relative return | {_number(before.relative_return, 3)} | {_number(after.relative_return, 3)} |",
        f"| Survived steps | {before.survived_steps} / {before.total_steps} | "
        f"{after.survived_steps} / {after.total_steps} |",
        f"| Action error | {_number(record['before']['action_error'], 4)} | "
        f"{_number(record['after']['action_error'], 4)} |",
    ])


class ImitationPanel:
    """Scores, reward readout and trace, rollout choice and the optimise button."""

    def __init__(
        self,
        gui: viser.GuiApi,
        *,
        on_optimise: Callable[[], None],
        on_source: Callable[[str], None],
        on_cancel: Callable[[], None] = lambda: None,
    ) -> None:
        self._on_source = on_source
        self._plotted: tuple[int, int] | None = None
        self._plotted_at = 0.0
        with gui.add_folder("Imitation (NPMP)"):
            self.summary = gui.add_markdown("Simulating…")
            self.reward = gui.add_markdown("")
            self.plot = gui.add_uplot(
                (np.zeros(1), np.zeros(1)),
                ({"label": "step"}, {"label": "reward", "stroke": "#1f77b4", "width": 2}),
                scales={"x": {"time": False, "auto": False, "range": (0, 1)},
                        "y": {"auto": False, "range": _REWARD_RANGE}},
                title="Tracking reward",
                legend={"show": False},
                aspect=2.0,
            )
            self.source = gui.add_dropdown("Rollout", (ONE_SHOT,), hint="Which run plays")
            self.ghost = gui.add_checkbox("Reference ghost", initial_value=True)
            self.optimise = gui.add_button(OPTIMISE_LABEL, icon=viser.Icon.SPARKLES)
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            self.cancel = gui.add_button(CANCEL_LABEL, icon=viser.Icon.X, color="red", visible=False)
            self.comparison = gui.add_markdown("")
        self.optimise.on_click(lambda _event: on_optimise())
        self.cancel.on_click(lambda _event: on_cancel())
        self.source.on_update(self._source_picked)

    def show_pending(self, what: str) -> None:
        self.summary.content = f"Simulating {what}…"
        self.reward.content = ""

    def show_rollout(self, rollout: Rollout) -> None:
        """Scores of ``rollout``; rescale the reward trace to its steps."""
        self.summary.content = rollout_markdown(rollout)
        steps = max(rollout.total_steps or 1, 1)
        self.plot.scales = {"x": {"time": False, "auto": False, "range": (0, steps)},
                            "y": {"auto": False, "range": _REWARD_RANGE}}
        self._plotted = None

    def show_sources(self, sources: Sequence[str], current: str) -> None:
        """Offer ``sources`` in the Rollout dropdown, with ``current`` chosen."""
        if tuple(self.source.options) != tuple(sources):
            self.source.options = tuple(sources)
        if self.source.value != current:
            self.source.value = current

    def show_frame(self, rollout: Rollout, frame: int, *, playing: bool) -> None:
        """Reward readout at ``frame`` and the trace up to it (throttled while playing)."""
        reward = rollout.reward_at(frame)
        if rollout.rewards is None:
            text = f"Step {frame} (no per-step reward for a {rollout.source})"
        elif reward is None:
            text = f"Step {frame}: " + ("start" if frame == 0 else "fallen, no reward")
        else:
            text = f"Tracking reward at step {frame}: **{reward:.3f}**"
        if self.reward.content != text:
            self.reward.content = text
        now = time.monotonic()
        key = (id(rollout), frame)
        if rollout.rewards is None or key == self._plotted:
            return
        if playing and now - self._plotted_at < _PLOT_PERIOD_S:
            return
        count = max(1, min(frame, len(rollout.rewards)))
        steps = np.arange(1, count + 1, dtype=float)
        values = np.asarray(rollout.rewards[:count], dtype=float)
        if len(rollout.rewards) == 0:
            steps, values = np.zeros(1), np.zeros(1)
        self.plot.data = (steps, values)
        self._plotted, self._plotted_at = key, now

    def show_optimising(self, clip: str) -> None:
        self.optimise.disabled = True
        self.progress.value = 0.0
        self.progress.visible = self.cancel.visible = True
        self.cancel.disabled = False
        self.comparison.content = (
            f"Optimising the latents of {clip}… (eq. 10, then rounds of relabelling by the expert, "
            "then a search in physics: one to two minutes for a 4 s clip)"
        )

    def show_progress(self, done: int, total: int) -> None:
        """Adam steps ``done`` of ``total``; the physics runs after the last one."""
        self.progress.value = 100.0 * done / max(total, 1)

    def show_cancelling(self) -> None:
        self.cancel.disabled = True
        self.comparison.content = "Cancelling…"

    def show_comparison(self, outcome: OptimiseOutcome | None, *, note: str = "") -> None:
        """Before / after of ``outcome`` (or ``note`` alone); ends an optimisation's display."""
        self.optimise.disabled = False
        self.progress.visible = self.cancel.visible = False
        self.comparison.content = note if outcome is None else comparison_markdown(outcome)

    def _source_picked(self, event: viser.GuiEvent) -> None:
        if event.client is not None:  # only a user's pick; show_sources sets it too
            self._on_source(str(self.source.value))
