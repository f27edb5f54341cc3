"""Playback state of one viewer: which frame of a clip is shown, and how time moves.

Pure logic, no GUI: the transport panel edits it, the viewer's clock advances it.

Usage::

    playback = Playback()
    playback.load(num_frames=120, dt_s=0.03)
    playback.playing = True
    playback.advance(1.0 / 30.0)     # wall-clock seconds since the last tick
    playback.frame_index             # int in [0, 120)
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field

MIN_SPEED = 0.25
MAX_SPEED = 2.0


@dataclass
class Playback:
    """Clip time, play/pause, speed and looping, guarded by a lock (GUI and clock threads).

    ``duration_s = (num_frames - 1) * dt_s`` is the time of the last frame; while looping,
    ``time_s`` runs over ``[0, num_frames * dt_s)`` so the last frame is shown for one step too.
    """

    num_frames: int = 1
    dt_s: float = 0.03
    time_s: float = 0.0
    playing: bool = False
    speed: float = 1.0
    loop: bool = True
    _lock: threading.RLock = field(default_factory=threading.RLock, repr=False, compare=False)

    @property
    def duration_s(self) -> float:
        """Time of the last frame, in seconds."""
        return max(self.num_frames - 1, 0) * self.dt_s

    @property
    def frame_index(self) -> int:
        """Frame shown at ``time_s``: the latest frame not after it, in ``[0, num_frames)``."""
        with self._lock:
            index = int(math.floor(self.time_s / self.dt_s + 1e-6))
            return min(max(index, 0), self.num_frames - 1)

    def load(self, *, num_frames: int, dt_s: float) -> None:
        """Switch to a clip of ``num_frames`` frames sampled every ``dt_s`` s; rewind to 0."""
        if num_frames < 1 or dt_s <= 0.0:
            raise ValueError(
                f"a clip needs num_frames >= 1 and dt_s > 0, got {num_frames} and {dt_s}"
            )
        with self._lock:
            self.num_frames = int(num_frames)
            self.dt_s = float(dt_s)
            self.time_s = 0.0

    def seek(self, time_s: float) -> None:
        """Jump to ``time_s`` (clamped to the clip)."""
        with self._lock:
            self.time_s = min(max(float(time_s), 0.0), self.duration_s)

    def set_speed(self, speed: float) -> None:
        """Playback rate, clamped to ``[MIN_SPEED, MAX_SPEED]``."""
        with self._lock:
            self.speed = min(max(float(speed), MIN_SPEED), MAX_SPEED)

    def toggle(self) -> bool:
        """Play if paused, pause if playing; playing from the end of an unlooped clip rewinds.

        Returns the new ``playing``.
        """
        with self._lock:
            self.playing = not self.playing
            if self.playing and not self.loop and self.time_s >= self.duration_s:
                self.time_s = 0.0
            return self.playing

    def advance(self, wall_dt_s: float) -> bool:
        """Move time on by ``wall_dt_s * speed`` when playing; wrap or stop at the end.

        Returns True when the shown frame changed.
        """
        with self._lock:
            if not self.playing or self.duration_s <= 0.0:
                return False
            before = self.frame_index
            time_s = self.time_s + wall_dt_s * self.speed
            period_s = self.num_frames * self.dt_s
            if self.loop and time_s >= period_s:
                # One period is num_frames frames, so the last frame shows for a step too.
                time_s = math.fmod(time_s, period_s)
            elif not self.loop and time_s > self.duration_s:
                time_s = self.duration_s
                self.playing = False
            self.time_s = time_s
            return self.frame_index != before
