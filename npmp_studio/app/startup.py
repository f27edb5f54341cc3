"""Background work held back while the app starts and while a tab opens.

The latent map's library encoding (``ModelService.start``) is the app's one long background
job. On 2 cores it competes with the browser drawing a new tab's first frames (software WebGL
in headless Chromium) and with viser's event loop for the GIL: started with the server, it
held the first humanoid back by about 5 s (bench/bench_app_startup.py: 7.5 s to the first
humanoid without it running, 12.4 s with it, same machine and load). So it starts once things
are quiet: ``LATENT_MAP_QUIET_S`` after the server starts or a tab connects, whichever is later.

Usage::

    deferred = DeferredStart(service.start, quiet_s=LATENT_MAP_QUIET_S)
    deferred.poke()       # the server started / a tab connected: wait another quiet_s
    deferred.cancel()     # the app stops
"""

from __future__ import annotations

import threading
from typing import Callable

LATENT_MAP_QUIET_S = 5.0
"""A tab's first frame takes 2-4 s after it connects on this machine; a little more than that."""


class DeferredStart:
    """Call ``start`` once, ``quiet_s`` after the latest :meth:`poke` (thread-safe)."""

    def __init__(self, start: Callable[[], object], *, quiet_s: float = LATENT_MAP_QUIET_S) -> None:
        if quiet_s < 0.0:
            raise ValueError(f"quiet_s must be >= 0, got {quiet_s}")
        self._start = start
        self.quiet_s = quiet_s
        self._lock = threading.Lock()
        self._timer: threading.Timer | None = None
        self.started = False
        self._cancelled = False

    def poke(self) -> None:
        """Something is busy now: start no earlier than ``quiet_s`` from now (no-op once started)."""
        with self._lock:
            if self.started or self._cancelled:
                return
            if self._timer is not None:
                self._timer.cancel()
            self._timer = threading.Timer(self.quiet_s, self._fire)
            self._timer.daemon = True
            self._timer.start()

    def cancel(self) -> None:
        """Never start (or no more, if already started: the callee stops itself)."""
        with self._lock:
            self._cancelled = True
            if self._timer is not None:
                self._timer.cancel()

    def _fire(self) -> None:
        with self._lock:
            if self.started or self._cancelled:
                return
            self.started = True
        self._start()
