"""Probe (issue 3): a clip's expert rebuilt from an MPC run with another horizon, against the
shipped expert, the same feedback-weight selection (``experts.tuning``) on the same seeds.

    OPENBLAS_NUM_THREADS=1 python bench/mpc_horizon.py OUT.json HORIZON CLIP [CLIP ...]    # resumable

The nominal goes to ``runs/mpc_horizon/<horizon>/<clip>.npz`` (not the shipped folder).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from npmp_studio.clips.build import write_json_atomic
from npmp_studio.experts.ilqr import ILQRConfig
from npmp_studio.experts.stage import ExpertConfig, atomic_savez, mpc_for_clip
from npmp_studio.experts.tuning import tune_clip
from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES, REPO_ROOT


def probe(clip: str, horizon: int) -> dict:
    started = time.perf_counter()
    run = mpc_for_clip(DEFAULT_REFERENCES, clip, ExpertConfig(mpc=ILQRConfig(horizon=horizon), candidates=()))
    nominal_dir = REPO_ROOT / "runs" / "mpc_horizon" / str(horizon)
    atomic_savez(nominal_dir / f"{clip}.npz", states=run["states"].astype(np.float32), controls=run["controls"].astype(np.float16))
    mpc_seconds = time.perf_counter() - started
    shipped = {r["clip"]: r for r in json.loads(DEFAULT_EXPERTS_SUMMARY.read_text())}[clip]
    result = {"clip": clip, "horizon": horizon, "mpc": run["record"], "mpc_seconds": round(mpc_seconds, 1),
              "shipped": {"normalized_length": shipped["normalized_length"], "mean_reward": shipped["mean_reward"],
                          "noise": shipped["noise"], "kept": shipped.get("feedback", {}).get("kept", "default")}}
    if run["record"]["normalized_length"] >= 1.0:  # a run that falls is no nominal for the whole clip
        result["tuning"] = tune_clip(clip, DEFAULT_REFERENCES, nominal_dir)
    result["seconds"] = round(time.perf_counter() - started, 1)
    return result


def main(argv: list[str]) -> int:
    if len(argv) < 3:
        print(__doc__, file=sys.stderr)
        return 2
    out, horizon = Path(argv[0]), int(argv[1])
    for clip in argv[2:]:
        done = json.loads(out.read_text()) if out.is_file() else []
        if any(d["clip"] == clip and d["horizon"] == horizon for d in done):
            continue
        done.append(probe(clip, horizon))
        write_json_atomic(out, done)
        print(json.dumps(done[-1]), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
