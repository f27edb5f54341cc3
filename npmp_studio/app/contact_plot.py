"""The picked clip's contact labels as a stance/flight timeline (the references stage's labels:
heels, toes and hands per frame), one lane per part, with flight phases counted.

Usage::

    timeline = ContactTimeline(client.gui)
    timeline.show(labels, dt_s=0.03)      # (T, 6) bool, or None when the library has none
"""

from __future__ import annotations

import numpy as np
import viser

from npmp_studio.references.contacts import PARTS, flight_phases

LANE_HEIGHT = 0.8
"""A part's lane rises by this much while it is in stance (lanes are one unit apart)."""
_COLOURS = ("#1f77b4", "#6baed6", "#d62728", "#ff9896", "#2ca02c", "#98df8a")
NO_LABELS = "No contact labels for this clip (the references library, `npmp-studio references`, has them)."


def contact_lanes(labels: np.ndarray, dt_s: float) -> tuple[np.ndarray, ...]:
    """(time (T,), lane_0 (T,), ..., lane_5 (T,)): lane j is ``j + 0.8`` in stance, ``j`` else."""
    labels = np.asarray(labels, dtype=bool)
    if labels.ndim != 2 or labels.shape[1] != len(PARTS):
        raise ValueError(f"contact labels must have shape (T, {len(PARTS)}), got {labels.shape}")
    time = np.arange(len(labels)) * dt_s
    return (time, *(j + LANE_HEIGHT * labels[:, j].astype(float) for j in range(len(PARTS))))


def contact_summary(labels: np.ndarray, dt_s: float) -> str:
    labels = np.asarray(labels, dtype=bool)
    stance = ", ".join(f"{part.replace('_', ' ')} {labels[:, j].mean():.0%}" for j, part in enumerate(PARTS))
    flights = flight_phases(labels)
    flight_s = sum(b - a for a, b in flights) * dt_s
    return f"Stance share: {stance}. Flight phases: {len(flights)} ({flight_s:.2f} s)."


class ContactTimeline:
    def __init__(self, gui: viser.GuiApi) -> None:
        with gui.add_folder("Contacts (stance / flight)", expand_by_default=False):
            self.summary = gui.add_markdown(NO_LABELS)
            self.plot = gui.add_uplot(
                contact_lanes(np.zeros((2, len(PARTS)), bool), 0.03),
                ({"label": "time (s)"},
                 *({"label": part.replace("_", " "), "stroke": colour, "width": 2} for part, colour in zip(PARTS, _COLOURS))),
                scales={"x": {"time": False}, "y": {"auto": False, "range": (-0.2, len(PARTS))}},
                title="Stance (raised) per part",
                aspect=2.0,
                visible=False,
            )

    def show(self, labels: np.ndarray | None, dt_s: float) -> None:
        if labels is None:
            self.summary.content = NO_LABELS
            self.plot.visible = False
            return
        self.plot.data = contact_lanes(labels, dt_s)
        self.summary.content = contact_summary(labels, dt_s)
        self.plot.visible = True
