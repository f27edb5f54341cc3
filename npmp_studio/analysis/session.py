"""``LatentSession``: a trained NPMP with a clip library, the façade of the latent tools (the CLI
commands and the app call it)."""

from __future__ import annotations

import threading
from functools import cached_property
from pathlib import Path

import numpy as np

from npmp_studio.analysis.optimise import OptimiseConfig, Progress, StopCheck, optimise_clip
from npmp_studio.analysis.pca import LatentProjection, fit_projection
from npmp_studio.analysis.splice import Segment, SpliceResult, splice
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.model.imitation import ImitationRun, encode_reference, expert_returns, imitate, make_env
from npmp_studio.model.train import load_model, weights_digest


def projection_path(model_path: str | Path) -> Path:
    """Where the library's latent PCA of a model lives: beside it, ``<model>.pca.json``."""
    model_path = Path(model_path)
    return model_path.with_name(model_path.stem + ".pca.json")


class LatentSession:
    def __init__(self, model_path: str | Path, library_path: str | Path, experts_json: str | Path | None = None,
                 nominal_dir: str | Path | None = None):
        self.model_path, self.library_path = Path(model_path), Path(library_path)
        self.model, self.train_config, self.meta = load_model(model_path)
        if not self.library_path.is_file():
            raise FileNotFoundError(f"{self.library_path}: no such clip library")
        self.library = ClipLibrary(self.library_path)
        self.expert_returns = expert_returns(experts_json)
        self.nominal_dir = None if nominal_dir is None else Path(nominal_dir)
        self._latents: dict[str, np.ndarray] = {}
        # One lock for the model and the cache: optimisation toggles requires_grad on the shared
        # networks, so calls from several threads (app tabs) take turns.
        self._lock = threading.RLock()

    @cached_property
    def model_id(self) -> str:
        """The digest of the model's weights: what the saved PCA and exported runs name."""
        return weights_digest(self.model)

    def clip_names(self) -> list[str]:
        return [info.name for info in self.library.infos()]

    def check_clip(self, clip: str) -> None:
        if clip not in self.clip_names():
            raise ValueError(f"{self.library_path} has no clip {clip!r}")

    def latents(self, clip: str) -> np.ndarray:
        """One-shot latents (posterior means) of a clip, cached."""
        self.check_clip(clip)
        with self._lock:
            if clip not in self._latents:
                self._latents[clip] = encode_reference(self.model, make_env(self.library.load(clip)))
            return self._latents[clip]

    def cached_latents(self) -> dict[str, np.ndarray]:
        """The one-shot latents computed so far (a copy)."""
        with self._lock:
            return dict(self._latents)

    def imitate(self, clip: str, latents: np.ndarray | None = None) -> ImitationRun:
        """The decoder in physics on ``clip`` with its one-shot (or the given) latents."""
        env = make_env(self.library.load(clip))
        latents = self.latents(clip) if latents is None else latents
        with self._lock:
            return imitate(self.model, env, latents)

    def has_working_expert(self, clip: str) -> bool:
        """Whether the summary's record of ``clip`` tracks the whole clip: only then is its nominal a
        demonstration to fit and its law a labeller (a record marked not working keeps the few
        steps its MPC ran)."""
        return clip in self.expert_returns

    def optimise(self, clip: str, config: OptimiseConfig = OptimiseConfig(), *,
                 should_stop: StopCheck | None = None, progress: Progress | None = None) -> dict:
        """Latent optimisation of ``clip`` (``optimise_clip``'s record); ``should_stop`` asked
        between Adam steps cancels it (OptimisationCancelled)."""
        self.check_clip(clip)
        # A clip whose expert does not track it (a truncated nominal) is fitted to its reference.
        nominal_dir = self.nominal_dir if self.has_working_expert(clip) else None
        with self._lock:
            return optimise_clip(self.model, self.library_path, clip, nominal_dir, self.expert_returns.get(clip), config,
                                 should_stop=should_stop, progress=progress)

    @cached_property
    def projection(self) -> LatentProjection:
        """The PCA saved beside the model if it covers this library's clips, else fitted now."""
        path = projection_path(self.model_path)
        if path.is_file():
            saved = LatentProjection.load(path)
            if set(saved.clips) == set(self.clip_names()) and saved.model_id == self.model_id:
                return saved
        return fit_projection({name: self.latents(name) for name in self.clip_names()}, model_id=self.model_id)

    def splice(self, specs: list[str], window: int = 0) -> SpliceResult:
        segments = [Segment.parse(s) for s in specs]
        with self._lock:
            return splice(self.model, self.library, segments, window, self._latents)
