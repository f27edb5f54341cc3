"""The transport panel: play/pause, time scrub, speed and loop, bound to a :class:`Playback`.

Usage::

    transport = TransportPanel(client.gui, playback)
    transport.load(duration_s=3.0, dt_s=0.03)   # a new clip: rescale the scrub slider
    transport.refresh()                        # each clock tick: show playback's time
"""

from __future__ import annotations

import viser

from npmp_studio.app.playback import MAX_SPEED, MIN_SPEED, Playback

PLAY_LABEL = "Play"
PAUSE_LABEL = "Pause"
_SPEED_STEP = 0.25


class TransportPanel:
    """GUI controls that edit one :class:`Playback`; the clock moves the slider back."""

    def __init__(self, gui: viser.GuiApi, playback: Playback) -> None:
        self._playback = playback
        with gui.add_folder("Transport"):
            self.play = gui.add_button(PLAY_LABEL, icon=viser.Icon.PLAYER_PLAY)
            self.time = gui.add_slider(
                "Time (s)", min=0.0, max=1.0, step=playback.dt_s, initial_value=0.0
            )
            self.frame = gui.add_markdown("Frame 0 / 0")
            self.speed = gui.add_slider(
                "Speed", min=MIN_SPEED, max=MAX_SPEED, step=_SPEED_STEP,
                initial_value=playback.speed,
            )
            self.loop = gui.add_checkbox("Loop", initial_value=playback.loop)
        self.play.on_click(lambda _event: self.toggle())
        self.time.on_update(self._scrubbed)
        self.speed.on_update(lambda event: playback.set_speed(event.target.value))
        self.loop.on_update(lambda event: setattr(playback, "loop", bool(event.target.value)))

    def load(self, *, duration_s: float, dt_s: float) -> None:
        """Rescale the scrub slider to a clip of ``duration_s`` (last frame's time) seconds."""
        self.time.step = dt_s
        self.time.max = max(duration_s, dt_s)
        self.refresh()

    def toggle(self) -> None:
        """Play or pause."""
        self._playback.toggle()
        self.refresh()

    def refresh(self) -> None:
        """Show the playback's time, frame and play state."""
        playback = self._playback
        label = PAUSE_LABEL if playback.playing else PLAY_LABEL
        if self.play.label != label:  # only changes go over the wire
            self.play.label = label
            self.play.icon = (
                viser.Icon.PLAYER_PAUSE if playback.playing else viser.Icon.PLAYER_PLAY
            )
        self.time.value = min(playback.time_s, playback.duration_s)
        frame = f"Frame {playback.frame_index + 1} / {playback.num_frames}"
        if self.frame.content != frame:
            self.frame.content = frame

    def _scrubbed(self, event: viser.GuiEvent) -> None:
        # Our own refresh sets the slider too (event.client is None then); only a user seeks.
        if event.client is not None:
            self._playback.seek(float(event.target.value))
