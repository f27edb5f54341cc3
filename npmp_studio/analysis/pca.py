"""PCA of latent trajectories (paper Fig. 4): one projection fitted on the latents of the whole
library, saved beside the model so every view shares it."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sklearn.decomposition import PCA

from npmp_studio.atomic import write_json


@dataclass(frozen=True)
class LatentProjection:
    mean: np.ndarray
    components: np.ndarray
    """(3, L)."""
    explained_variance_ratio: np.ndarray
    clips: tuple[str, ...]
    model_id: str = ""
    """Which model's latents (data hash and steps): a projection of another model is refitted."""

    def project(self, latents: np.ndarray) -> np.ndarray:
        """(T, 3) coordinates of a latent trajectory (T, L)."""
        return (np.asarray(latents, dtype=float) - self.mean) @ self.components.T

    def save(self, path: str | Path) -> None:
        path = Path(path)
        payload = {"mean": self.mean.tolist(), "components": self.components.tolist(),
                   "explained_variance_ratio": self.explained_variance_ratio.tolist(), "clips": list(self.clips),
                   "model_id": self.model_id}
        write_json(path, payload, indent=None)

    @staticmethod
    def load(path: str | Path) -> "LatentProjection":
        path = Path(path)
        try:
            data = json.loads(path.read_text())
            return LatentProjection(np.asarray(data["mean"]), np.asarray(data["components"]),
                                    np.asarray(data["explained_variance_ratio"]), tuple(data["clips"]), data.get("model_id", ""))
        except (OSError, KeyError, json.JSONDecodeError) as error:
            raise ValueError(f"{path}: not a latent projection ({error})") from error


def fit_projection(latents_by_clip: dict[str, np.ndarray], components: int = 3, model_id: str = "") -> LatentProjection:
    names = sorted(latents_by_clip)
    stacked = np.concatenate([latents_by_clip[n] for n in names])
    pca = PCA(n_components=components, svd_solver="full").fit(stacked)
    return LatentProjection(pca.mean_, pca.components_, pca.explained_variance_ratio_, tuple(names), model_id)
