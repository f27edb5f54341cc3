"""The clip browser panel: search, category and split filters, a clip picker and its card.

Usage::

    browser = ClipBrowser(client.gui, studio.clips(), studio.categories(), on_pick=play)
    browser.show(reference)          # fill the card of the picked clip
"""

from __future__ import annotations

from typing import Callable, Sequence

import viser

from npmp_studio.clips.trajectory import ClipInfo, ReferenceTrajectory

ALL = "All"
SPLITS = (ALL, "train", "held_out")
NO_MATCH = "(no matching clip)"


def filter_clips(
    clips: Sequence[ClipInfo], *, text: str = "", category: str = ALL, split: str = ALL
) -> list[ClipInfo]:
    """Clips whose name or description holds every word of ``text`` (any case), in the given
    category and split (``ALL`` for any), in their library order."""
    words = text.lower().split()
    matches = []
    for clip in clips:
        if category != ALL and clip.category != category:
            continue
        if split != ALL and clip.split != split:
            continue
        haystack = f"{clip.name} {clip.description}".lower()
        if all(word in haystack for word in words):
            matches.append(clip)
    return matches


def clip_markdown(reference: ReferenceTrajectory) -> str:
    """The card of one clip: timing, provenance, split and retargeting quality, as markdown."""
    info = reference.info
    lines = [f"**{info.name}**"]
    if info.description:
        lines.append(f"_{info.description}_")
    lines += [
        "",
        f"- Duration: {reference.duration_s:.2f} s",
        f"- Frames: {reference.num_frames} at {1.0 / reference.dt_s:.1f} Hz",
        f"- Source: {info.source} ({info.format})",
        f"- Category: {info.category}",
        f"- Split: {info.split}",
    ]
    if info.parent:
        lines.append(f"- Cut from: {info.parent}, frame {info.start_frame}")
    if info.mirrored:
        lines.append("- Mirrored")
    report = info.report
    if report is None:
        lines += ["", "Retarget quality: not measured"]
    else:
        lines += [
            "",
            "**Retarget quality**",
            "",
            f"- Keypoint error: mean {report.mean_keypoint_error_cm:.2f} cm, "
            f"max {report.max_keypoint_error_cm:.2f} cm",
            f"- Max foot penetration: {report.max_foot_penetration_cm:.2f} cm",
            f"- Foot skate: {report.foot_skate_cm_per_s:.2f} cm/s",
            f"- Clamped frames: {report.clamped_frames}",
        ]
        physics = report.notes.get("references")
        if physics:  # a library written by the references stage
            before, after = physics["before"], physics["after"]
            lines += [
                "",
                "**Physical consistency** (before -> after)",
                "",
                f"- Residual root force: {before['residual_force_mean_n']:.0f} -> {after['residual_force_mean_n']:.0f} N",
                f"- Max joint torque / limit: {before['max_torque_ratio']:.2f} -> {after['max_torque_ratio']:.2f}",
                f"- Flight frames: {physics['flight_frames']}",
            ]
            if physics.get("keypoint_error_vs_mocap_cm_after") is not None:
                lines.append(
                    f"- Keypoint error vs mocap: {physics['keypoint_error_vs_mocap_cm_before']:.2f} -> "
                    f"{physics['keypoint_error_vs_mocap_cm_after']:.2f} cm"
                )
    return "\n".join(lines)


class ClipBrowser:
    """Filters and picker in one GUI folder; calls ``on_pick(name)`` when a clip is chosen."""

    def __init__(
        self,
        gui: viser.GuiApi,
        clips: Sequence[ClipInfo],
        categories: Sequence[str],
        *,
        on_pick: Callable[[str], None],
    ) -> None:
        self._clips = list(clips)
        self._on_pick = on_pick
        with gui.add_folder("Clips"):
            self.search = gui.add_text("Search", initial_value="", hint="Name or description")
            self.category = gui.add_dropdown("Category", (ALL, *categories))
            self.split = gui.add_dropdown("Split", SPLITS)
            self.count = gui.add_markdown("")
            self.clip = gui.add_dropdown("Clip", self._options(self._clips))
            self.card = gui.add_markdown("")
        self._update_count(len(self._clips))
        for control in (self.search, self.category, self.split):
            control.on_update(lambda _event: self.refilter())
        self.clip.on_update(lambda _event: self._picked())

    @property
    def matches(self) -> list[ClipInfo]:
        """Clips that pass the current filters."""
        return filter_clips(
            self._clips,
            text=self.search.value,
            category=self.category.value,
            split=self.split.value,
        )

    def refilter(self) -> None:
        """Offer the clips matching the filters; keeps the pick if it still matches."""
        matches = self.matches
        self._update_count(len(matches))
        self.clip.options = self._options(matches)  # picks the first match if the pick left

    def add(self, info: ClipInfo, *, select: bool = False) -> None:
        """Offer one more clip (an upload; replaces a clip of the same name), and with
        ``select`` pick it, clearing the filters that would hide it."""
        self._clips = [clip for clip in self._clips if clip.name != info.name] + [info]
        if select:
            # Widening the filters first keeps the current pick (it still matches), so only
            # the final pick below starts a simulation.
            if self.search.value and info not in self.matches:
                self.search.value = ""
            if self.category.value not in (ALL, info.category):
                self.category.value = ALL
            if self.split.value not in (ALL, info.split):
                self.split.value = ALL
        self.refilter()
        if select and self.clip.value == info.name:
            self._on_pick(info.name)  # the same name again (a re-upload): setting it would not fire
        elif select:
            self.clip.value = info.name

    def show(self, reference: ReferenceTrajectory) -> None:
        """Fill the card with ``reference``'s metadata."""
        self.card.content = clip_markdown(reference)

    def _picked(self) -> None:
        if self.clip.value != NO_MATCH:
            self._on_pick(self.clip.value)

    def _update_count(self, num_matches: int) -> None:
        self.count.content = f"{num_matches} of {len(self._clips)} clips"

    @staticmethod
    def _options(clips: Sequence[ClipInfo]) -> tuple[str, ...]:
        return tuple(clip.name for clip in clips) or (NO_MATCH,)
