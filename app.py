"""NPMP Studio: ``python app.py [--host H] [--port P] [--library PATH] [--model PATH] [--search-rounds N] ...``.

Serves the app in the browser (http://127.0.0.1:8080 by default): with the shipped model, the
NPMP-driven simulated humanoid on the references library; without a model file, the library
viewer. All UI lives in ``npmp_studio.app``; this file only parses flags.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from npmp_studio.analysis.optimise import OptimiseConfig
from npmp_studio.app.viewer import DEFAULT_HOST, DEFAULT_PORT, run_app
from npmp_studio.errors import LibraryError
from npmp_studio.facade import DEFAULT_MODEL


@dataclass(frozen=True)
class AppArgs:
    """Explore the motor-primitive space of a trained NPMP (or browse a library without one)."""

    host: str = DEFAULT_HOST
    """Interface to serve on."""
    port: int = DEFAULT_PORT
    """Port to serve on."""
    library: Path | None = None
    """HDF5 clip library (dm_control mocap layout); default: assets/references.h5 with a model,
    assets/library.h5 without."""
    model: Path = DEFAULT_MODEL
    """Trained NPMP; the library viewer alone when the file does not exist."""
    relabel_rounds: int = OptimiseConfig.relabel_rounds
    """The Optimise button's rounds of relabelling by the expert after the fit (0: paper eq. 10 alone)."""
    search_rounds: int = OptimiseConfig.search_rounds
    """The Optimise button's rounds of search in physics after the relabelling (0: none)."""
    wide_search_rounds: int = OptimiseConfig.wide_search_rounds
    """Rounds of the second search from further back, only while the best run still falls (0: none).
    The defaults are the full optimisation (one to two minutes a clip on 2 cores); fewer rounds
    answer sooner and track less well (docs/RESULTS.md, latent tools)."""


def main() -> None:
    args = tyro.cli(AppArgs)
    try:
        optimise = OptimiseConfig(relabel_rounds=args.relabel_rounds, search_rounds=args.search_rounds,
                                  wide_search_rounds=args.wide_search_rounds)
    except ValueError as error:
        raise SystemExit(f"app.py: {error}") from None
    try:
        run_app(args.library, model=args.model, host=args.host, port=args.port, optimise_config=optimise)
    except (LibraryError, FileNotFoundError, ValueError) as error:  # a missing or wrong --model / --library
        raise SystemExit(f"app.py: {error}") from None


if __name__ == "__main__":
    main()
