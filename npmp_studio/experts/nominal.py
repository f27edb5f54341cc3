"""Experts from the shipped nominals: a clip's expert is its MPC run and TVLQR gains in the
experts' work folder (``runs/experts``, 4 MB a clip, not shipped) or, on a fresh checkout, its
shipped nominal (``assets/experts/<clip>.npz``: states and controls) with the gains fitted again
along it by the experts stage's own functions: the same law, seconds per clip instead of a file
read (about 0.15 s per control step on 2 cores). Fitted gains are kept in ``<work
folder>/fitted_gains/`` (float32, ~5 MB a 4 s clip, keyed by the nominal file's hash), so a clip
pays the fit once.

A nominal may carry its own LQR weights (``feedback_weights``, a JSON ``FeedbackConfig``, written
by :mod:`npmp_studio.experts.tuning` for clips whose expert falls less with other weights): the
gains are then fitted with those, and the work folder's gains (fitted with the default weights)
are not used for that clip. The weights are inside the file, so its hash, which keys the cached
gains and every dataset made with them, changes with them.

Usage::

    expert, source = find_expert("deepmimic_walk", work_dir=Path("runs/experts"), nominal_dir=Path("assets/experts"))
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from npmp_studio.atomic import save_npz
from npmp_studio.experts.feedback import FeedbackConfig, FeedbackPolicy, linearise, lqr_gains, sanitise_jacobians
from npmp_studio.experts.stage import Expert, load_expert
from npmp_studio.humanoid import load_humanoid


def nominal_digest(nominal_dir: Path, clip: str) -> str:
    """SHA-1 of the clip's shipped nominal file: what its fitted gains (and data made with them) are keyed by."""
    return hashlib.sha1(nominal_path(nominal_dir, clip).read_bytes()).hexdigest()


def nominal_path(nominal_dir: Path, clip: str) -> Path:
    return Path(nominal_dir) / f"{clip}.npz"


def load_nominal(nominal_dir: Path, clip: str) -> tuple[np.ndarray, np.ndarray]:
    """The clip's shipped nominal as float64: states (S + 1, nx) and controls (S, nu)."""
    with np.load(nominal_path(nominal_dir, clip)) as nominal:
        return nominal["states"].astype(float), nominal["controls"].astype(float)


def nominal_weights(nominal_dir: Path, clip: str) -> FeedbackConfig | None:
    """The LQR weights the clip's shipped nominal carries (None: none, the default weights; or no nominal)."""
    path = nominal_path(nominal_dir, clip)
    if not path.is_file():
        return None
    with np.load(path) as nominal:
        if "feedback_weights" not in nominal.files:
            return None
        try:
            return FeedbackConfig(**json.loads(str(nominal["feedback_weights"])))
        except (TypeError, ValueError) as error:
            raise ValueError(f"{path}: feedback_weights is not a FeedbackConfig ({error})") from error


def has_expert(clip: str, *, work_dir: Path, nominal_dir: Path) -> bool:
    """Whether ``clip`` has an expert: its gains in the work folder or its shipped nominal."""
    work = Path(work_dir)
    in_work = (work / f"{clip}.npz").is_file() and (work / "feedback" / f"{clip}.npz").is_file()
    return in_work or nominal_path(nominal_dir, clip).is_file()


def weights_digest(weights: FeedbackConfig) -> str:
    """The part of a fitted-gains cache key that names a law's LQR weights (a ``FeedbackConfig``)."""
    said = dataclasses.asdict(weights)
    if not weights.balance:  # the balance cost off: the digest the caches fitted before it have
        del said["balance"]
    return json.dumps(said, sort_keys=True)


def find_expert(clip: str, *, work_dir: Path, nominal_dir: Path, tuned: bool = True) -> tuple[Expert, str]:
    """The expert of ``clip`` and where its gains came from; FileNotFoundError without one.
    ``tuned``: with the LQR weights the nominal carries (``experts.tuning``); False: the
    default weights whatever the nominal carries (latent optimisation's labels, which the
    decoder fits better from the default law: docs/RESULTS.md)."""
    weights = nominal_weights(nominal_dir, clip) if tuned else None
    if weights is None:
        try:
            return load_expert(work_dir, clip), "work folder"
        except FileNotFoundError:
            pass
    path = nominal_path(nominal_dir, clip)
    if not path.is_file():
        raise FileNotFoundError(f"{clip!r} has no expert: no gains under {work_dir} and no nominal {path}")
    states, controls = load_nominal(nominal_dir, clip)
    digest = nominal_digest(nominal_dir, clip)
    if weights is not None:  # the file's hash covers them already; said again so no other law's cache can match
        digest += ":" + weights_digest(weights)
    cache = Path(work_dir) / "fitted_gains" / f"{clip}.npz"
    gains = _cached_gains(cache, digest, len(controls))
    source = "fitted along the nominal (cached)" if weights is None else "fitted along the nominal with its own weights (cached)"
    if gains is None:
        body = load_humanoid()
        a, b, _ = sanitise_jacobians(*linearise(body, states[:-1], controls))
        # float32 as stored, so a fresh fit and a cached one give the same law
        gains = lqr_gains(body, a, b, weights or FeedbackConfig(), states).astype(np.float32)
        _store_gains(cache, digest, gains)
        source = "fitted along the nominal" if weights is None else "fitted along the nominal with its own weights"
    policy = FeedbackPolicy(states[:-1], controls, gains.astype(float))
    return Expert(clip, {"clip": clip}, policy), source


def _cached_gains(cache: Path, digest: str, steps: int) -> np.ndarray | None:
    """The cached gains if they were fitted on this nominal; None otherwise (or unreadable)."""
    try:
        with np.load(cache) as stored:
            if str(stored["nominal_sha1"]) == digest and len(stored["gains"]) == steps:
                return stored["gains"]
    except (OSError, KeyError, ValueError):
        pass
    return None


def _store_gains(cache: Path, digest: str, gains: np.ndarray) -> None:
    """Atomically (a temporary file renamed); a cache that cannot be written is skipped."""
    try:
        save_npz(cache, gains=gains, nominal_sha1=np.array(digest))
    except OSError:
        pass
