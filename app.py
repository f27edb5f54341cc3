"""NPMP Studio's viewer: ``python app.py [--host H] [--port P] [--library PATH]``.

Serves the clip library in the browser (http://127.0.0.1:8080 by default). All UI lives in
``npmp_studio.app``; this file only parses flags.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from npmp_studio.app.viewer import DEFAULT_HOST, DEFAULT_PORT, run_app
from npmp_studio.errors import LibraryError
from npmp_studio.facade import DEFAULT_LIBRARY as SHIPPED_LIBRARY


@dataclass(frozen=True)
class AppArgs:
    """Browse and play the reference clips of a library."""

    host: str = DEFAULT_HOST
    """Interface to serve on."""
    port: int = DEFAULT_PORT
    """Port to serve on."""
    library: Path = SHIPPED_LIBRARY
    """HDF5 clip library (dm_control mocap layout) to browse."""


def main() -> None:
    args = tyro.cli(AppArgs)
    try:
        run_app(args.library, host=args.host, port=args.port)
    except LibraryError as error:
        raise SystemExit(f"app.py: {error}") from None


if __name__ == "__main__":
    main()
