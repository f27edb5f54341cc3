"""NPMP Studio: ``python app.py [--host H] [--port P] [--library PATH] [--model PATH]``.

Serves the app in the browser (http://127.0.0.1:8080 by default): with the shipped model, the
NPMP-driven simulated humanoid on the references library; without a model file, the library
viewer. All UI lives in ``npmp_studio.app``; this file only parses flags.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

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


def main() -> None:
    args = tyro.cli(AppArgs)
    try:
        run_app(args.library, model=args.model, host=args.host, port=args.port)
    except LibraryError as error:
        raise SystemExit(f"app.py: {error}") from None


if __name__ == "__main__":
    main()
