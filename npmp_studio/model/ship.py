"""Ship a trained run: ``models/<name>.pt`` (weights, config, normalisers, data hash), its model
card ``models/<name>.json`` (config, data hash, training time and hardware, the evaluation table)
and the library's latent PCA ``models/<name>.pca.json``.

    python -m npmp_studio.model.ship RUN_DIR EVAL_JSON [--name npmp]
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from npmp_studio.atomic import atomic_path, write_json


def write_card(path: Path, config: dict, meta: dict, evaluation: dict) -> None:
    card = {
        "name": path.stem,
        "paper": "Merel, Hasenclever et al., Neural probabilistic motor primitives for humanoid control, ICLR 2019",
        "config": config,
        "data_hash": meta["data_hash"],
        "training_clips": meta["clips"],
        "steps": meta["steps"],
        **({"init_from": meta["init_from"]} if "init_from" in meta else {}),  # steps above are the run's own
        "train_time_s": meta["train_time_s"],
        "hardware": meta["hardware"],
        "torch": meta["torch"],
        "seed": meta["seed"],
        "evaluation": evaluation,
    }
    write_json(path, card)


def main(argv: list[str] | None = None) -> int:
    from npmp_studio.analysis.pca import fit_projection
    from npmp_studio.analysis.session import LatentSession, projection_path
    from npmp_studio.facade import DEFAULT_EXPERTS_SUMMARY, DEFAULT_REFERENCES, REPO_ROOT
    from npmp_studio.model.train import load_model

    parser = argparse.ArgumentParser(description="Copy a trained run into models/ with its card and PCA")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("evaluation", type=Path, help="npmp-studio eval --json output of this run's model")
    parser.add_argument("--name", default="npmp")
    args = parser.parse_args(argv)
    source = args.run_dir / "model.pt"
    _, config, meta = load_model(source)
    evaluation = json.loads(args.evaluation.read_text())
    models = REPO_ROOT / "models"
    models.mkdir(exist_ok=True)
    target = models / f"{args.name}.pt"
    with atomic_path(target) as temp:
        shutil.copyfile(source, temp)
    write_card(models / f"{args.name}.json", json.loads(config.to_json()), meta, evaluation)
    session = LatentSession(target, DEFAULT_REFERENCES, DEFAULT_EXPERTS_SUMMARY)
    projection = fit_projection({n: session.latents(n) for n in session.clip_names()}, model_id=session.model_id)
    projection.save(projection_path(target))
    print(f"shipped {target} ({target.stat().st_size / 1e6:.1f} MB); PCA explained variance {projection.explained_variance_ratio.round(3).tolist()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
