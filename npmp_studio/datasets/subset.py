"""A smaller BC dataset nested in a larger one, for data-size comparisons.

``python -m npmp_studio.datasets.subset SRC DST N`` writes ``DST/bc/<clip>.h5`` with N rollouts
of each clip of ``SRC/bc``: the first N/2 clip-start rollouts and the first N - N/2 random-start
ones, so the subset is drawn as ``npmp-studio rollouts --rollouts N`` draws its rollouts (half
from the clip start, half from random steps) and every step of it is in the larger set; the
comparison of the two is then the amount of data alone. ``DST/lfpc`` links to ``SRC/lfpc``.
Files are written to a temporary name and renamed; existing outputs are kept (resumable).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import h5py
import numpy as np

from npmp_studio.atomic import atomic_path


def subset_file(source: Path, target: Path, rollouts: int) -> int:
    """Write ``rollouts`` of ``source``'s episodes to ``target``; returns the steps kept."""
    with h5py.File(source, "r") as f:
        config = json.loads(f.attrs["config"])
        total = int(config["rollouts"])
        if len(f["episode_length"]) != total:
            raise ValueError(f"{source}: {len(f['episode_length'])} episodes, its config says {total}")
        first_random = round(total * (1.0 - config["random_start_fraction"]))
        from_start, from_random = rollouts // 2, rollouts - rollouts // 2
        if from_start > first_random or from_random > total - first_random:
            raise ValueError(f"{source}: {first_random} clip-start and {total - first_random} random-start rollouts, "
                             f"fewer than the {from_start} and {from_random} asked for")
        keep = np.r_[0:from_start, first_random:first_random + from_random]
        starts, lengths = f["episode_start"][:], f["episode_length"][:]
        rows = np.concatenate([np.arange(starts[e], starts[e] + lengths[e]) for e in keep])
        with atomic_path(target) as tmp, h5py.File(tmp, "w") as g:
            for key, data in f.items():
                if key.startswith("episode_"):
                    values = data[:][keep]
                    if key == "episode_start":
                        values = np.concatenate([[0], np.cumsum(lengths[keep])[:-1]]).astype(data.dtype)
                    g.create_dataset(key, data=values)
                else:
                    chunks = True if data.chunks is None or data.chunks[0] > len(rows) else data.chunks
                    g.create_dataset(key, data=data[:][rows], chunks=chunks, compression=data.compression)
            for key, value in f.attrs.items():
                g.attrs[key] = value
            g.attrs["config"] = json.dumps({**config, "rollouts": rollouts, "subset_of": total})
    return len(rows)


def subset_dataset(source_dir: Path, target_dir: Path, rollouts: int) -> dict[str, int]:
    """Every clip of ``source_dir/bc`` cut to ``rollouts``; returns the steps kept per clip."""
    if rollouts < 1:
        raise ValueError(f"rollouts must be at least 1, got {rollouts}")
    files = sorted((source_dir / "bc").glob("*.h5"))
    if not files:
        raise FileNotFoundError(f"{source_dir / 'bc'}: no BC files (run `npmp-studio rollouts` first)")
    (target_dir / "bc").mkdir(parents=True, exist_ok=True)
    if (source_dir / "lfpc").is_dir() and not (target_dir / "lfpc").exists():
        (target_dir / "lfpc").symlink_to((source_dir / "lfpc").resolve())
    kept = {}
    for path in files:
        out = target_dir / "bc" / path.name
        if not out.is_file():
            kept[path.stem] = subset_file(path, out, rollouts)
    return kept


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 3 or not args[2].isdigit():
        print("usage: python -m npmp_studio.datasets.subset SRC DST ROLLOUTS", file=sys.stderr)
        return 2
    try:
        kept = subset_dataset(Path(args[0]), Path(args[1]), int(args[2]))
    except (ValueError, FileNotFoundError) as error:
        print(f"subset: {error}", file=sys.stderr)
        return 2
    print(f"{len(kept)} clips written to {args[1]}, {sum(kept.values())} steps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
