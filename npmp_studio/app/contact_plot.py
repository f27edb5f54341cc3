"""The picked clip's contact labels as a stance/flight timeline (the references stage's labels:
heels, toes and hands per frame), one lane per part, with flight phases counted, and the
stage's verdict on the clip's physics (residual force, torque) with the command that says why.

Usage::

    timeline = ContactTimeline(client.gui)
    timeline.show(labels, dt_s=0.03)      # (T, 6) bool, or None when the library has none
    timeline.show(labels, 0.03, physics_summary(name, clip.info.report.notes.get("references")))
"""

from __future__ import annotations

import numpy as np
import viser

from npmp_studio.references.contacts import PARTS, flight_phases
from npmp_studio.references.quality import FORCE_TARGET_N, TORQUE_RATIO_TARGET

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


def physics_summary(name: str, references_report: dict | None) -> str:
    """The references stage's verdict on a clip (its stored report), and how to ask why."""
    if not references_report or "after" not in references_report:
        return ""
    after = references_report["after"]
    force, torque = after["residual_force_mean_n"], after["max_torque_ratio"]
    missed = [label for label, ok in (("force", force <= FORCE_TARGET_N), ("torque", torque <= TORQUE_RATIO_TARGET)) if not ok]
    verdict = "meets both physics targets" if not missed else (
        f"misses the {' and '.join(missed)} target{'s' if len(missed) > 1 else ''}; why: "
        f"`python -m npmp_studio.references.diagnosis --clip {name}`")
    return (f"Physics: residual root force {force:.0f} N mean (target <= {FORCE_TARGET_N:.0f}), max joint torque "
            f"{torque:.2f}x its limit (target <= {TORQUE_RATIO_TARGET}): {verdict}.")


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

    def show(self, labels: np.ndarray | None, dt_s: float, physics: str = "") -> None:
        """``physics``: :func:`physics_summary` of the clip, shown under the stance shares."""
        if labels is None:
            self.summary.content = NO_LABELS
            self.plot.visible = False
            return
        self.plot.data = contact_lanes(labels, dt_s)
        self.summary.content = contact_summary(labels, dt_s) + (f"\n\n{physics}" if physics else "")
        self.plot.visible = True
