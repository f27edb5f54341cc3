"""The trained NPMP for every tab: one :class:`LatentSession`, its caches, and the threads that
do the long work (simulation, latent optimisation, splicing, encoding the library) off the UI.

All tabs share one service. Results are cached per clip behind a lock; the model is shared, so
the calls that are not safe to overlap are serialised: encoding (``LatentSession`` caches
latents in a plain dict) and optimisation (it toggles ``requires_grad`` on the model's
parameters). A background thread encodes every clip for the latent map and steps aside while a
user's job runs.

Usage::

    service = ModelService(LatentSession(model, library, experts_json, nominal_dir))
    service.start()                                   # begins encoding the library
    future = service.submit(service.one_shot, "cmu_002_01")
    rollout = future.result()                         # Rollout with qpos, ghost and rewards
    service.latent_map()                              # LatentMap: what is encoded so far
    service.close()
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Callable, TypeVar

import numpy as np

from npmp_studio.analysis.optimise import OptimiseConfig, Progress, StopCheck
from npmp_studio.analysis.pca import LatentProjection
from npmp_studio.analysis.session import LatentSession, projection_path
from npmp_studio.app.rollout import ONE_SHOT, OPTIMISED, Rollout
from npmp_studio.clips.trajectory import ReferenceTrajectory

T = TypeVar("T")
_WORKERS = 2
"""User jobs at once: one tab optimising must not hold up another tab's pick."""
BOX_CLIP = 0.6
"""Unit-box coordinates are clipped to [-BOX_CLIP, BOX_CLIP]: outliers sit just outside."""
_BOX_PERCENTILES = (1.0, 99.0)
_BOX_SLACK = 0.75
"""A new track this far out of the unit box's centre (half-size 0.5) refits the box."""
_TORCH_THREADS = 1
"""Intra-op threads of each worker. The model's ops here are tiny (one step of a small MLP, or
a few hundred steps at once when optimising) and several workers run at once: more threads only
spin against each other (OpenMP's busy wait made encoding 40x slower on 2 cores). OpenMP keeps
the count per thread, so every worker sets it for itself."""
_FILL_YIELD_S = 0.05
"""How long the library encoder sleeps while a user's job runs, before looking again."""

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LatentMap:
    """The latent PCA of the clips encoded so far: tracks (T, 3) in PCA coordinates.

    ``centre`` and ``scale`` (3,) fit the tracks into a unit box: ``(track - centre) * scale``
    puts the 1st to 99th percentile of each axis in [-0.5, 0.5], and the rare outliers are
    clipped just outside it. Each axis gets its own scale: the first component carries several
    times the variance of the others and would flatten the map. ``version`` grows with every
    change, so a view redraws only on change.
    """

    version: int = 0
    encoded: int = 0
    total: int = 0
    tracks: dict[str, np.ndarray] = field(default_factory=dict)
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    explained_variance_ratio: np.ndarray | None = None
    projection: LatentProjection | None = None

    @property
    def ready(self) -> bool:
        """Whether there is a projection to draw with."""
        return self.projection is not None

    def to_box(self, points: np.ndarray) -> np.ndarray:
        """PCA coordinates (..., 3) into the unit box (outliers clipped to ``BOX_CLIP``)."""
        return np.clip((np.asarray(points, dtype=float) - self.centre) * self.scale, -BOX_CLIP, BOX_CLIP)

    def project(self, latents: np.ndarray) -> np.ndarray:
        """Latents (T, L) to unit-box coordinates (T, 3); needs ``ready``."""
        if self.projection is None:
            raise RuntimeError("the latent projection is not available yet")
        return self.to_box(self.projection.project(latents))


@dataclass(frozen=True)
class OptimiseOutcome:
    """``LatentSession.optimise``'s record and the optimised latents played in physics."""

    result: dict
    """before / after summaries, seconds, demonstration, latents (T, L), initial_latents."""
    rollout: Rollout
    one_shot: Rollout


def _limit_torch_threads() -> None:
    import torch

    torch.set_num_threads(_TORCH_THREADS)


def _unit_box(tracks: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Centre (3,) and per-axis scale (3,) that put the 1st to 99th percentile of ``tracks``'
    points into [-0.5, 0.5]^3."""
    if not tracks:
        return np.zeros(3), np.ones(3)
    points = np.concatenate(list(tracks.values()))
    low, high = np.percentile(points, _BOX_PERCENTILES, axis=0)
    extent = np.maximum(high - low, 1e-9)
    return (low + high) / 2.0, 1.0 / extent


class ModelService:
    """Thread-safe façade of one :class:`LatentSession` for all tabs of the app."""

    def __init__(self, session: LatentSession, *, workers: int = _WORKERS,
                 optimise_config: OptimiseConfig = OptimiseConfig()) -> None:
        self.session = session
        self.optimise_config = optimise_config
        """What the Optimise button runs (the default: the full optimisation; ``app.py``'s
        ``--relabel-rounds`` / ``--search-rounds`` / ``--wide-search-rounds`` trade quality for time)."""
        self.clips: list[str] = session.clip_names()
        self.categories: dict[str, str] = {info.name: info.category for info in session.library.infos()}
        self._executor = ThreadPoolExecutor(
            max_workers=workers, thread_name_prefix="studio-model", initializer=_limit_torch_threads
        )
        self._lock = threading.Lock()  # the caches below
        self._encode_lock = threading.Lock()
        self._optimise_lock = threading.Lock()
        self._encoded: dict[str, np.ndarray] = {}
        """{clip: (T, L) latents} encoded so far."""
        self._one_shot: dict[str, Rollout] = {}
        self._optimised: dict[str, OptimiseOutcome] = {}
        self._map = LatentMap(total=len(self.clips))
        self._active_jobs = 0
        self._stop = threading.Event()
        self._filler: threading.Thread | None = None

    # --- lifecycle ------------------------------------------------------------------------

    def start(self) -> "ModelService":
        """Start encoding every clip for the latent map (a daemon thread); returns at once."""
        if self._filler is None:
            self._filler = threading.Thread(target=self._fill, name="studio-latent-map", daemon=True)
            self._filler.start()
        return self

    def close(self) -> None:
        """Stop the encoder and drop queued jobs (running ones finish on their own)."""
        self._stop.set()
        self._executor.shutdown(wait=False, cancel_futures=True)
        if self._filler is not None:
            self._filler.join(timeout=5.0)

    def submit(self, function: Callable[..., T], *args: object) -> "Future[T]":
        """Run ``function(*args)`` on a worker thread; the library encoder waits meanwhile."""

        def job() -> T:
            with self._lock:
                self._active_jobs += 1
            try:
                return function(*args)
            finally:
                with self._lock:
                    self._active_jobs -= 1

        return self._executor.submit(job)

    # --- per clip (blocking: call them through submit from UI code) ---------------------------

    def reference(self, clip: str) -> ReferenceTrajectory:
        return self.session.library.load(clip)

    def expert_return(self, clip: str) -> float | None:
        return self.session.expert_returns.get(clip)

    def latents(self, clip: str) -> np.ndarray:
        """(T, L) one-shot latents of ``clip`` (posterior means), cached by the session."""
        with self._encode_lock:
            latents = self.session.latents(clip)
        with self._lock:
            self._encoded[clip] = latents
        self._add_track(clip, latents)
        return latents

    def one_shot(self, clip: str) -> Rollout:
        """The NPMP imitating ``clip`` in physics with its one-shot latents, cached."""
        with self._lock:
            cached = self._one_shot.get(clip)
        if cached is not None:
            return cached
        latents = self.latents(clip)
        run = self.session.imitate(clip, latents=latents)
        rollout = Rollout.from_imitation(
            self.reference(clip), run, latents, source=ONE_SHOT, expert_return=self.expert_return(clip)
        )
        with self._lock:
            return self._one_shot.setdefault(clip, rollout)

    def optimised(self, clip: str) -> OptimiseOutcome | None:
        """The cached optimisation of ``clip``, if one ran."""
        with self._lock:
            return self._optimised.get(clip)

    def optimise(
        self, clip: str, *, should_stop: StopCheck | None = None, progress: Progress | None = None
    ) -> OptimiseOutcome:
        """Optimise ``clip``'s latents (paper eq. 10, then relabelling rounds and a search in physics: one to two minutes for a 4 s clip) and run them in physics, cached.

        ``should_stop`` is asked between Adam steps: True raises OptimisationCancelled (nothing
        cached); ``progress(done, total)`` follows the steps."""
        cached = self.optimised(clip)
        if cached is not None:
            return cached
        one_shot = self.one_shot(clip)
        with self._optimise_lock:
            result = self.session.optimise(clip, self.optimise_config, should_stop=should_stop, progress=progress)
        run = self.session.imitate(clip, latents=result["latents"])
        rollout = Rollout.from_imitation(
            self.reference(clip), run, result["latents"], source=OPTIMISED,
            expert_return=self.expert_return(clip),
        )
        outcome = OptimiseOutcome(result, rollout, one_shot)
        with self._lock:
            return self._optimised.setdefault(clip, outcome)

    def splice(self, specs: list[str], window: int) -> Rollout:
        """Run a splice of ``specs`` ("clip:start-end"); ValueError for a bad spec."""
        if not specs:
            raise ValueError("a splice needs at least one segment: add one first")
        for spec in specs:  # encode (and cache) each clip first, outside the splice itself
            clip = spec.rsplit(":", 1)[0]
            if clip in self.categories:
                self.latents(clip)
        with self._encode_lock:  # splice copies the session's latent dict: no writer meanwhile
            result = self.session.splice(specs, window=window)
        first = self.reference(specs[0].rsplit(":", 1)[0])
        return Rollout.from_splice(result, name=" + ".join(specs), dt_s=first.dt_s)

    # --- the latent map -------------------------------------------------------------------

    def latent_map(self) -> LatentMap:
        """What is encoded so far (an immutable snapshot)."""
        with self._lock:
            return self._map

    def _add_track(self, clip: str, latents: np.ndarray) -> None:
        with self._lock:
            current = self._map
            if current.projection is None or clip in current.tracks:
                return
            track = current.projection.project(latents)
            tracks = {**current.tracks, clip: track}
            # Refitting the box redraws every track in every tab: keep it while the new track
            # stays near it; the encoder refits it once more at the end.
            raw = (track - current.centre) * current.scale
            inside = bool(current.tracks) and float(np.percentile(np.abs(raw), 99.0)) <= _BOX_SLACK
            centre, scale = (current.centre, current.scale) if inside else _unit_box(tracks)
            self._map = LatentMap(
                version=current.version + 1, encoded=current.encoded, total=current.total,
                tracks=tracks, centre=centre, scale=scale,
                explained_variance_ratio=current.explained_variance_ratio,
                projection=current.projection,
            )

    def _set_map(self, **changes: object) -> None:
        with self._lock:
            current = self._map
            values = {name: getattr(current, name) for name in LatentMap.__dataclass_fields__}
            values.update(changes)
            values["version"] = current.version + 1
            self._map = LatentMap(**values)

    def _saved_projection_covers_library(self) -> bool:
        path = projection_path(self.session.model_path)
        if not path.is_file():
            return False
        try:
            return set(LatentProjection.load(path).clips) == set(self.clips)
        except ValueError:
            return False

    def _use_projection(self) -> None:
        with self._encode_lock:  # fitting reads every clip's latents from the session's cache
            projection = self.session.projection
        self._set_map(projection=projection, explained_variance_ratio=projection.explained_variance_ratio)
        with self._lock:
            encoded = dict(self._encoded)
        for clip, latents in encoded.items():
            self._add_track(clip, latents)

    def _fill(self) -> None:
        _limit_torch_threads()
        try:
            # A saved projection can draw each clip as it is encoded; without one the PCA is
            # fitted on all clips, so the map appears when the last clip is encoded.
            if self._saved_projection_covers_library():
                self._use_projection()
            for index, clip in enumerate(self.clips):
                while self._busy() and not self._stop.is_set():
                    self._stop.wait(_FILL_YIELD_S)
                if self._stop.is_set():
                    return
                self.latents(clip)
                if index + 1 < len(self.clips):
                    self._set_map(encoded=index + 1)
            if not self.latent_map().ready:
                self._use_projection()
            with self._lock:
                centre, scale = _unit_box(self._map.tracks)
            # The count reaches the total only with the projection and the final box in place,
            # so "all encoded" means "the map is complete" to whoever polls it.
            self._set_map(centre=centre, scale=scale, encoded=len(self.clips))
        except Exception:  # the map is an extra: the rest of the app goes on without it
            _log.exception("encoding the library for the latent map failed")

    def _busy(self) -> bool:
        with self._lock:
            return self._active_jobs > 0
