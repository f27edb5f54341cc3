"""Copy a trained high-level policy into ``models/`` for the app's drive mode:
``python -m npmp_studio.reuse.ship RUN_DIR [OUT]`` (default ``models/hl_<task>.pt``).

The copy stores its model and library paths relative to the repository and the identity of
the decoder it was trained through, so the app refuses it if ``models/npmp.pt`` changes.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import torch

from npmp_studio.facade import DEFAULT_HL_POLICIES, DEFAULT_MODEL
from npmp_studio.reuse.train import POLICY_FORMAT, ReuseTrainConfig, decoder_id, write_policy


def ship_policy(run_dir: str | Path, out: str | Path | None = None) -> Path:
    source = Path(run_dir) / "policy.pt"
    if not source.is_file():
        raise FileNotFoundError(f"{source}: no policy (is {run_dir} a train-reuse folder?)")
    payload = torch.load(source, map_location="cpu", weights_only=True)
    if payload.get("format") != POLICY_FORMAT:
        raise ValueError(f"{source}: not an NPMP Studio high-level policy")
    config = ReuseTrainConfig.from_dict(json.loads(payload["config"]))
    meta = json.loads(payload["meta"])
    meta.setdefault("decoder", decoder_id(config.model))
    if Path(config.model).resolve() != DEFAULT_MODEL.resolve():
        # Trained through a run's model.pt: the shipped policy must find the shipped copy of
        # that decoder, since the run folder is not part of a checkout.
        if not DEFAULT_MODEL.is_file() or decoder_id(DEFAULT_MODEL) != meta["decoder"]:
            raise ValueError(f"{source}: trained through {config.model} (decoder {meta['decoder']}), which is not the "
                             f"shipped {DEFAULT_MODEL}; ship that model first (python -m npmp_studio.model.ship)")
        config = dataclasses.replace(config, model=str(DEFAULT_MODEL))
    meta["run"] = Path(run_dir).name
    out = Path(out) if out is not None else DEFAULT_HL_POLICIES[config.env.task]
    write_policy(out, payload["state_dict"], tuple(payload["sizes"]), config, meta)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not 1 <= len(argv) <= 2:
        print("usage: python -m npmp_studio.reuse.ship RUN_DIR [OUT]", file=sys.stderr)
        return 2
    try:
        print(ship_policy(*argv))
    except (FileNotFoundError, ValueError) as error:
        print(error, file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
