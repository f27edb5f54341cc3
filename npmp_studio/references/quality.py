"""The references stage's table for docs/RESULTS.md, from its JSON report.

``python -m npmp_studio.references.quality assets/references_report.json``
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

FORCE_TARGET_N = 50.0
TORQUE_RATIO_TARGET = 1.2
KEYPOINT_RISE_TARGET_CM = 1.0
KEYPOINT_POLISH_MAX_FLOAT_SHARE = 0.5
"""A keypoint fit is kept only if at most this share of its labelled stance part-frames float
more than 1 cm above the floor (or no more than in the fit it starts from, where that share is
higher already): the mocap's feet float in some clips, and with the keypoints weighed up the
sole-point rows can give way. Over the 67 shipped references that meet force and torque the
share is at most 47% (median 8%); cmu_005_04_s0's keypoint fit met all three numbers with 82%,
its stance parts a median 1.6 cm up (docs/RESULTS.md, "Minimax rounds after the keypoint polish,
applied")."""


def keypoint_rise_cm(report: dict) -> float:
    """Rise of the mean keypoint error against the mocap (the displacement where not known)."""
    before, after = report.get("keypoint_error_vs_mocap_cm_before"), report.get("keypoint_error_vs_mocap_cm_after")
    if before is None or after is None:
        return report["keypoint_displacement_cm_mean"]
    return after - before


def passes(report: dict) -> tuple[bool, bool, bool]:
    after = report["after"]
    return (
        after["residual_force_mean_n"] <= FORCE_TARGET_N,
        after["max_torque_ratio"] <= TORQUE_RATIO_TARGET,
        keypoint_rise_cm(report) <= KEYPOINT_RISE_TARGET_CM,
    )


def quality_markdown(reports: dict[str, dict]) -> str:
    lines = [
        "| clip | flight frames | residual force mean / p90 (N) before -> after | residual torque mean / p90 (N m) before -> after "
        "| frames over a torque limit before -> after | max torque / limit after | flight |a - g| before -> after (m/s^2) "
        "| stance slide / float share before -> after | keypoint error vs mocap (cm) before -> after | LM iterations | time scale |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    dynamic_ok = both_ok = all_ok = 0
    failures = []
    for name, r in sorted(reports.items()):
        b, a = r["before"], r["after"]
        force_ok, torque_ok, keypoint_ok = passes(r)
        dynamic_ok += force_ok
        both_ok += force_ok and torque_ok
        all_ok += force_ok and torque_ok and keypoint_ok
        if not (force_ok and torque_ok):
            failures.append(f"{name} ({'force' if not force_ok else ''}{' ' if not (force_ok or torque_ok) else ''}{'torque' if not torque_ok else ''})")
        lines.append(
            f"| {name} | {r['flight_frames']} "
            f"| {b['residual_force_mean_n']:.0f} / {b['residual_force_p90_n']:.0f} -> {a['residual_force_mean_n']:.0f} / {a['residual_force_p90_n']:.0f} "
            f"| {b['residual_torque_mean_nm']:.0f} / {b['residual_torque_p90_nm']:.0f} -> {a['residual_torque_mean_nm']:.0f} / {a['residual_torque_p90_nm']:.0f} "
            f"| {b['frames_over_torque_limit']:.0%} -> {a['frames_over_torque_limit']:.0%} | {a['max_torque_ratio']:.2f} "
            f"| {b['flight_com_acceleration_error_m_s2']:.1f} -> {a['flight_com_acceleration_error_m_s2']:.1f} "
            f"| {b['stance_slide_share']:.0%} / {b['stance_float_share']:.0%} -> {a['stance_slide_share']:.0%} / {a['stance_float_share']:.0%} "
            f"| {_error_text(r)} | {_iterations_text(r)} | {_scale_text(r)} |"
        )
    total = len(reports)
    slowed = sorted(name for name, r in reports.items() if r.get("time_scale", 1.0) != 1.0)

    def stat(key, when):
        return float(np.median([r[when][key] for r in reports.values()]))

    summary = [
        f"- Clips: {total}. Mean residual force <= {FORCE_TARGET_N:.0f} N: {dynamic_ok}/{total}; and no joint over "
        f"{TORQUE_RATIO_TARGET:.0%} of its limit: {both_ok}/{total} ({both_ok / max(total, 1):.0%}); and keypoints "
        f"error against the mocap rising <= {KEYPOINT_RISE_TARGET_CM} cm: {all_ok}/{total}.",
        f"- Median over clips, before -> after: residual force {stat('residual_force_mean_n', 'before'):.0f} -> "
        f"{stat('residual_force_mean_n', 'after'):.0f} N; residual torque {stat('residual_torque_mean_nm', 'before'):.0f} -> "
        f"{stat('residual_torque_mean_nm', 'after'):.0f} N m; frames over a torque limit "
        f"{stat('frames_over_torque_limit', 'before'):.0%} -> {stat('frames_over_torque_limit', 'after'):.0%}; max torque/limit "
        f"{stat('max_torque_ratio', 'before'):.2f} -> {stat('max_torque_ratio', 'after'):.2f}; keypoint shift "
        f"{float(np.median([r['keypoint_displacement_cm_mean'] for r in reports.values()])):.2f} cm.",
        f"- Not meeting force and torque: {', '.join(failures) if failures else 'none'}",
    ]
    def force_torque_tries(r: dict) -> list[list[dict]]:
        return [[t for t in b.get("optimiser_tries", []) if "keypoint_polish_try" not in t] for b in _builds(r)]

    def tried(r: dict, key: str) -> bool:
        return any(key in t for b in _builds(r) for t in b.get("optimiser_tries", []))

    if any(len(tries) > 1 for r in reports.values() for tries in force_torque_tries(r)):
        retried = sorted(name for name, r in reports.items() if any(len(tries) > 1 for tries in force_torque_tries(r)))
        kept = [name for name in retried if _mark(reports[name], "optimiser_try")]
        summary.append(f"- Retried optimisation (after a miss): {len(retried)} clips; the retry met both targets and was "
                       f"kept on {len(kept)}" + (f": {', '.join(kept)}" if kept else ""))
        polished = [name for name in retried if tried(reports[name], "polish_try")]
        if polished:
            kept = [name for name in polished if _mark(reports[name], "polish_try")]
            summary.append(f"- Polished (a near miss after the retries, optimised again from its result): {len(polished)} "
                           f"clips; met both targets and kept on {len(kept)}" + (f": {', '.join(kept)}" if kept else ""))
        smoothed = [name for name in retried if tried(reports[name], "smoothed_restart")]
        if smoothed:
            kept = [f"{name} (restart {_mark(reports[name], 'smoothed_restart')})" for name in smoothed
                    if _mark(reports[name], "smoothed_restart")]
            summary.append(f"- Smoothed restarts (polished again from the closest fit, its root height averaged over the "
                           f"supported frames): {len(smoothed)} clips; the kept fit descends from one on {len(kept)}"
                           + (f": {', '.join(kept)}" if kept else ""))
        minimaxed = [name for name in retried if tried(reports[name], "minimax_round")]
        if minimaxed:
            kept = [f"{name} (round {_mark(reports[name], 'minimax_round')})" for name in minimaxed
                    if _mark(reports[name], "minimax_round")]
            summary.append(f"- Minimax polish (the frames still over the limit weighed up round by round): {len(minimaxed)} "
                           f"clips; met both targets and kept on {len(kept)}" + (f": {', '.join(kept)}" if kept else ""))
    keypoint_polished = sorted(name for name, r in reports.items() if tried(r, "keypoint_polish_try"))
    if keypoint_polished:
        kept = [f"{name} (try {_mark(reports[name], 'keypoint_polish_try')}"
                + (f", minimax round {_mark(reports[name], 'keypoint_minimax_round')})" if _mark(reports[name], "keypoint_minimax_round") else ")")
                for name in keypoint_polished if _mark(reports[name], "keypoint_polish_try")]
        summary.append(f"- Keypoint polish (meeting force and torque, keypoints risen > {KEYPOINT_RISE_TARGET_CM} cm: fitted again "
                       f"with the keypoints weighed up, kept with no more than {KEYPOINT_POLISH_MAX_FLOAT_SHARE:.0%} of the stance part-frames "
                       f"floating over 1 cm): {len(keypoint_polished)} clips; met all three and kept on {len(kept)}"
                       + (f": {', '.join(kept)}" if kept else ""))
    if slowed or any("time_scale_tries" in r for r in reports.values()):
        scaled = [f"{name} ({reports[name]['time_scale']:g}x)" for name in slowed]
        summary.append(f"- Slowed down (time scale > 1): {len(slowed)} clips" + (f": {', '.join(scaled)}" if slowed else ""))
    grounded = sorted(f"{name} ({r['floating_support_m']:g} m)" for name, r in reports.items() if "floating_support_m" in r)
    if grounded:
        summary.append(f"- Made with floating support (raised stances taken as support, put on the floor): {', '.join(grounded)}")
    planted = sorted(name for name, r in reports.items() if "planted_speed_m_s" in r)
    if planted:
        summary.append(f"- Made with planted feet (still feet inside labelled flights taken as stance): {', '.join(planted)}")
    held = sorted(name for name, r in reports.items() if "held_height_m" in r)
    if held:
        summary.append(f"- Made with held points on the floor (sole points that push kept within 2 cm of it): {', '.join(held)}")
    forced = sorted(f"{name} (round {_mark(r, 'minimax_round') or _mark(r, 'keypoint_minimax_round')}, over {r['minimax_force_over_n']:g} N)"
                    for name, r in reports.items() if "minimax_force_over_n" in r)
    if forced:
        summary.append("- Made with force rounds (the minimax rounds also weighed up the root rows of the frames over a "
                       f"force): {', '.join(forced)}")
    gated = sorted(f"{name} (within {r['polish_max_miss']:g}x)" for name, r in reports.items() if "polish_max_miss" in r)
    if gated:
        summary.append("- Polished past the default gate (the closest try beyond twice the targets, let in by "
                       f"--polish-max-miss): {', '.join(gated)}")
    return "\n".join(summary) + "\n\n" + "\n".join(lines) + "\n"


def _scale_text(report: dict) -> str:
    """The kept scale, and each tried scale's mean residual force and max torque ratio."""
    tries = report.get("time_scale_tries")
    kept = f"{report.get('time_scale', 1.0):g}"
    if not tries or len(tries) == 1:
        return kept
    tried = ", ".join(f"{t['time_scale']:g}: {t['residual_force_mean_n']:.0f} N / {t['max_torque_ratio']:.2f}" for t in tries)
    return f"{kept} (tried {tried})"


def _builds(report: dict):
    """A reference's report, then those of the earlier builds it started from (``first_from``:
    the stage's ``earlier_build``), newest first."""
    while report:
        yield report
        report = report.get("earlier_build")


def _mark(report: dict, key: str):
    """Which retry, polish or round the kept reference is (``key``), in whichever build made it; None if none."""
    return next((b[key] for b in _builds(report) if b.get(key)), None)


def _iterations_text(report: dict) -> str:
    """The kept optimisation's iterations, and which retry or polish it was if not the first
    (in this build or in the earlier one it started from)."""
    kept, polish = _mark(report, "optimiser_try"), _mark(report, "polish_try")
    text = f"{report['optimiser_iterations']}" + (f" (retry {kept})" if kept else "")
    minimax = _mark(report, "minimax_round")
    keypoint = _mark(report, "keypoint_polish_try")
    restart = _mark(report, "smoothed_restart")
    return (text + (f" (polish {polish})" if polish else "") + (f" (smoothed restart {restart})" if restart else "")
            + (f" (minimax round {minimax})" if minimax else "")
            + (f" (keypoint polish {keypoint})" if keypoint else "")
            + (f" (its minimax round {_mark(report, 'keypoint_minimax_round')})" if _mark(report, "keypoint_minimax_round") else ""))


def _error_text(report: dict) -> str:
    before, after = report.get("keypoint_error_vs_mocap_cm_before"), report.get("keypoint_error_vs_mocap_cm_after")
    if before is None or after is None:
        return f"shift {report['keypoint_displacement_cm_mean']:.2f}"
    return f"{before:.2f} -> {after:.2f}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    path = Path(argv[0]) if argv else Path("assets/references_report.json")
    print(quality_markdown(json.loads(path.read_text())["clips"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
