"""Probe (issue 9): the stored references measured with each frame's contacts widened to the
frames its acceleration spans.

A frame's acceleration is the second difference over frames t-1..t+1, so a foot that lands
between t and t+1 pushes on the body during part of what frame t measures, while the stage's
measurement lets only the parts labelled at t carry force there. This measures every clip of a
references library twice: with the labels as stored, and with a part in contact at t when it
is labelled at t-1, t or t+1 (the 3 cm height gate on the sole points is kept). If the
residual at take-offs and landings came from that mismatch, the second count would be higher.

    python bench/contact_window.py OUT.json [--library assets/references.h5]

docs/RESULTS.md, "Contacts over the frames a frame's acceleration spans".
"""

from __future__ import annotations

import argparse

import numpy as np

from npmp_studio.clips.build import write_json_atomic
from npmp_studio.clips.library import ClipLibrary
from npmp_studio.facade import DEFAULT_REFERENCES
from npmp_studio.humanoid import load_humanoid
from npmp_studio.references.dynamics import inverse_dynamics
from npmp_studio.references.quality import FORCE_TARGET_N, TORQUE_RATIO_TARGET


def widened(labels: np.ndarray) -> np.ndarray:
    """(T, P) labels with each frame's contacts the union of frames t-1, t and t+1."""
    out = labels.copy()
    out[1:] |= labels[:-1]
    out[:-1] |= labels[1:]
    return out


def meets(summary: dict) -> bool:
    return summary["residual_force_mean_n"] <= FORCE_TARGET_N and summary["max_torque_ratio"] <= TORQUE_RATIO_TARGET


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("--library", default=str(DEFAULT_REFERENCES))
    args = parser.parse_args(argv)
    library, body = ClipLibrary(args.library), load_humanoid()
    rows = []
    for name in library.names():
        labels = library.extras(name).get("contacts")
        if labels is None:
            parser.error(f"{args.library}: clip {name!r} has no contact labels (not written by `npmp-studio references`)")
        labels = np.asarray(labels, dtype=bool)
        clip = library.load(name)
        as_stored = inverse_dynamics(body, clip.qpos, clip.dt_s, labels).summary()
        window = inverse_dynamics(body, clip.qpos, clip.dt_s, widened(labels)).summary()
        rows.append({"clip": name, "category": clip.info.category, "as_stored": as_stored, "widened": window})
        print(f"{name}: {as_stored['residual_force_mean_n']:.1f} N / {as_stored['max_torque_ratio']:.2f} -> "
              f"{window['residual_force_mean_n']:.1f} N / {window['max_torque_ratio']:.2f}", flush=True)
    summary = {key: sum(meets(r[key]) for r in rows) for key in ("as_stored", "widened")}
    write_json_atomic(args.out, {"clips": rows, "meeting_force_and_torque": summary})
    forces = {key: float(np.median([r[key]["residual_force_mean_n"] for r in rows])) for key in ("as_stored", "widened")}
    print(f"clips meeting force and torque: {summary['as_stored']} as stored, {summary['widened']} widened, of {len(rows)}; "
          f"median residual force {forces['as_stored']:.1f} -> {forces['widened']:.1f} N")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
