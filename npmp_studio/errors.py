"""Error types. Each message names the file and says what was expected and what was found."""

from __future__ import annotations

from pathlib import Path


class NpmpStudioError(Exception):
    """Base class of every error this package raises on purpose."""


class ClipImportError(NpmpStudioError):
    """A motion file could not be turned into a reference trajectory."""

    def __init__(self, path: str | Path, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


class MalformedFileError(ClipImportError):
    """The file is empty, truncated, not the format it claims, or holds NaN/inf values."""


class UnknownFormatError(ClipImportError):
    """No importer recognises the file."""


class UnmappedRigError(ClipImportError):
    """A BVH rig whose bone names match no preset; the message lists the bones found."""


class LibraryError(NpmpStudioError):
    """A clip library file is missing, unreadable or not in the expected layout."""
