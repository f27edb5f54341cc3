"""How long open-loop control survives in physics, on the raw library and on the physically
consistent references: a check that the references stage makes clips easier to track.

    OPENBLAS_NUM_THREADS=1 python bench/open_loop_survival.py [--clips N]

For each clip: (a) raw library, actions that servo to the reference angles; (b) references,
the same; (c) references, the feed-forward nominal. Reports the normalised length survived
(steps before dm_control's termination error exceeds 0.3, over the clip's steps).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from npmp_studio.clips.library import ClipLibrary
from npmp_studio.facade import DEFAULT_LIBRARY, DEFAULT_REFERENCES
from npmp_studio.sim import ReferenceFeatures, TrackingConfig, TrackingEnv


def survival(library_path, name, actions=None) -> float:
    env = TrackingEnv(ReferenceFeatures.from_library(library_path, name), TrackingConfig(initial_activation="hold_reference"))
    env.reset(0)
    steps = 0
    while True:
        action = env.hold_action() if actions is None else actions[steps]
        result = env.step(action)
        if result.failed:
            break
        steps += 1
        if result.done:
            break
    return steps / env.last_step


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=0, help="only the first N clips (0: all)")
    args = parser.parse_args()
    references = ClipLibrary(DEFAULT_REFERENCES)
    names = references.names()[: args.clips or None]
    rows = []
    for name in names:
        ctrl = references.extras(name)["ctrl"].astype(float)
        rows.append((name, survival(DEFAULT_LIBRARY, name), survival(DEFAULT_REFERENCES, name), survival(DEFAULT_REFERENCES, name, ctrl)))
        print(f"{name:28s} raw+servo {rows[-1][1]:.2f}  refs+servo {rows[-1][2]:.2f}  refs+feedforward {rows[-1][3]:.2f}", flush=True)
    values = np.array([r[1:] for r in rows])
    print(f"\nmedian normalised length over {len(rows)} clips: raw+servo {np.median(values[:, 0]):.3f}, "
          f"refs+servo {np.median(values[:, 1]):.3f}, refs+feedforward {np.median(values[:, 2]):.3f}")
    print(f"mean: raw+servo {values[:, 0].mean():.3f}, refs+servo {values[:, 1].mean():.3f}, refs+feedforward {values[:, 2].mean():.3f}")


if __name__ == "__main__":
    main()
