"""``npmp-studio``: the command line, a thin layer over :class:`npmp_studio.facade.Studio`."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import tyro

from npmp_studio.errors import NpmpStudioError
from npmp_studio.facade import DEFAULT_LIBRARY, DEFAULT_REFERENCES, DEFAULT_REFERENCES_WORK, LibraryBuildConfig, Studio


def import_clips(
    files: Annotated[tuple[Path, ...], tyro.conf.Positional],
    /,
    out: Path = DEFAULT_LIBRARY,
    report: Path | None = None,
    bone_map: Path | None = None,
    cmu_index: Path | None = None,
    mirror: bool = False,
    no_snippets: bool = False,
) -> int:
    """Import motion files (BVH, AMC, DeepMimic, dm_control HDF5) into a clip library.

    Args:
        files: Motion files; the format of each is detected from its content.
        out: Library to create or append to (written atomically).
        report: Where to write the JSON report {"clips": [...], "errors": [...]}.
        bone_map: JSON object of keypoint -> bone name for a BVH rig no preset knows.
        cmu_index: CMU index CSV with trial descriptions (default: the shared one, if present).
        mirror: Also store a left/right mirrored copy of each clip.
        no_snippets: Keep clips longer than 6 s whole instead of cutting 2-6 s snippets.
    """
    if not files:
        print("npmp-studio import: give at least one motion file", file=sys.stderr)
        return 2
    studio = Studio(out)
    result = studio.import_files(
        list(files), bone_map=bone_map, cmu_index=cmu_index, snippets=not no_snippets, mirror=mirror, report_path=report
    )
    print(f"imported {len(result.clips)} clips into {out}; {len(result.errors)} files failed")
    for error in result.errors:
        print(f"  error: {error['error']}", file=sys.stderr)
    return 1 if result.errors else 0


def build_library(
    data_dir: Path = LibraryBuildConfig.data_dir,
    out: Path = LibraryBuildConfig.out,
    report: Path = LibraryBuildConfig.report,
    mirror: bool = LibraryBuildConfig.mirror,
) -> int:
    """Build the shipped library from every clip in the shared data folder.

    Args:
        data_dir: Folder holding cmu_bvh_iclone/, amc/ and deepmimic/.
        out: Library file to write (replaced only when complete).
        report: JSON report of every clip's retarget quality.
        mirror: Also store mirrored copies.
    """
    _, result = Studio.build_library(LibraryBuildConfig(data_dir=data_dir, out=out, report=report, mirror=mirror))
    print(f"built {out}: {len(result.clips)} clips, {len(result.errors)} files failed; report in {report}")
    for error in result.errors:
        print(f"  error: {error['error']}", file=sys.stderr)
    return 1 if result.errors else 0


def references(
    library: Path = DEFAULT_LIBRARY,
    out: Path = DEFAULT_REFERENCES,
    report: Path = DEFAULT_REFERENCES.with_name("references_report.json"),
    work_dir: Path = DEFAULT_REFERENCES_WORK,
    clip: tuple[str, ...] = (),
    workers: int = 1,
) -> int:
    """Make every reference physically consistent: contact labels, stance/flight repair,
    dynamics-aware optimisation, and the feed-forward nominal for the experts.

    Args:
        library: Clip library to read (dm_control mocap layout).
        out: Library of physically consistent references to write (atomically, at the end).
        report: JSON report, per clip, before and after.
        work_dir: Per-clip results; a killed run resumes from here.
        clip: Only these clips (default: all).
        workers: Worker processes.
    """
    from npmp_studio.facade import build_references

    if workers < 1:
        print("npmp-studio references: --workers must be at least 1", file=sys.stderr)
        return 2
    reports = build_references(library, out, work_dir=work_dir, report=report, names=list(clip) or None, workers=workers)
    print(f"wrote {out}: {len(reports)} clips; report in {report}")
    return 0


def experts(
    library: Path = DEFAULT_REFERENCES,
    category: tuple[str, ...] = ("walk", "run"),
    clip: tuple[str, ...] = (),
    workers: int = 1,
    work_dir: Path = DEFAULT_REFERENCES_WORK.parent / "experts",
) -> int:
    """Tracking experts (iLQR MPC, TVLQR feedback, noise evaluation) for clips of the
    references library; resumable; writes assets/experts.json and assets/experts/<clip>.npz.

    Args:
        library: References library (from ``npmp-studio references``).
        category: Clip categories to cover (ignored when --clip is given).
        clip: Only these clips.
        workers: Worker processes.
        work_dir: Per-clip results; a killed run resumes from here.
    """
    from npmp_studio.clips.library import ClipLibrary
    from npmp_studio.experts.stage import build_experts

    if workers < 1:
        print("npmp-studio experts: --workers must be at least 1", file=sys.stderr)
        return 2
    infos = ClipLibrary(library).infos()
    names = list(clip) or [info.name for info in infos if info.category in category]
    unknown = sorted(set(clip) - {info.name for info in infos})
    if unknown:
        print(f"npmp-studio experts: {library} has no clips {unknown}", file=sys.stderr)
        return 2
    assets = DEFAULT_REFERENCES.parent
    records = build_experts(library, assets / "experts.json", assets / "experts", work_dir=work_dir, names=names, workers=workers)
    print(f"{len(records)} experts in {assets / 'experts.json'}")
    return 0


def app(library: Path = DEFAULT_LIBRARY, host: str = "127.0.0.1", port: int = 8080) -> int:
    """Start the web app (viser) on the library.

    Args:
        library: Clip library to browse.
        host: Interface to bind; 127.0.0.1 unless you mean to share it.
        port: Port of http://HOST:PORT.
    """
    from npmp_studio.app.viewer import run_app

    run_app(library=library, host=host, port=port)
    return 0


COMMANDS = {
    "import": import_clips,
    "build-library": build_library,
    "references": references,
    "experts": experts,
    "app": app,
}


def main(argv: list[str] | None = None) -> int:
    try:
        return int(tyro.extras.subcommand_cli_from_dict(COMMANDS, args=argv) or 0)
    except NpmpStudioError as error:
        print(f"npmp-studio: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
