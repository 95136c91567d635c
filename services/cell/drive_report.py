"""What ``handeye drive`` reports: a line per target, the episodes summed up, and the keys a
calibration or a touch test that did not run leaves null. Figures that need the cell's truth are
null on a real cell."""

from __future__ import annotations

from typing import Any

import numpy as np

from services.cell.cells import DriveCell
from services.cell.episode import Episode


def episode_row(cell: DriveCell, tolerance_m: float, target_base_m: Any, episode: Episode) -> dict[str, Any]:
    """One target's line of the report: by the cell's truth where it has one."""
    truth = cell.truth()
    error_mm = None if truth is None else float(np.linalg.norm(truth[1] - truth[0]) * 1e3)
    noise = np.array(episode.noise_mm) if episode.noise_mm else None
    return {
        "target_base_m": None if target_base_m is None else np.asarray(target_base_m).tolist(),
        "reached": None if error_mm is None else error_mm <= tolerance_m * 1e3,
        "error_mm": error_mm,
        "steps": episode.moves,
        "done": episode.done,
        "refused": episode.refused,
        "unseen": episode.unseen,
        "noise_warning": episode.noise_warning,
        # median over the episode's sightings: target along, across; tip along, across (mm)
        "sigma_mm": None if noise is None else np.round(np.median(noise, axis=0), 4).tolist(),
    }


def target_line(i: int, n: int, row: dict[str, Any]) -> str:
    if row["reached"] is None:
        line = f"target {i + 1}/{n}: {'done' if row['done'] else 'not done'} in {row['steps']:2d} steps"
    else:
        line = (
            f"target {i + 1}/{n}: {'reached' if row['reached'] else 'MISSED '} {row['error_mm']:8.3f} mm "
            f"in {row['steps']:2d} steps"
        )
        if row["done"]:
            line += ", done"
    if row["refused"]:
        line += f", refused: {row['refused']}"
    if row["unseen"]:
        line += f", ended unseen: {row['unseen']}"
    return line


def episode_summary(episodes: list[Episode], rows: list[dict[str, Any]]) -> dict[str, Any]:
    scored = [r for r in rows if r["error_mm"] is not None]
    errors_mm = np.array([r["error_mm"] for r in scored])
    steps = np.array([r["steps"] for r in rows])
    latency_ms = np.array([t for e in episodes for t in e.act_latency_ms])
    sigmas = np.array([r["sigma_mm"] for r in rows if r["sigma_mm"] is not None])
    warnings = [r["noise_warning"] for r in rows if r["noise_warning"]]
    summary = {
        "reached_fraction": float(np.mean([r["reached"] for r in scored])) if scored else None,
        "median_error_mm": float(np.median(errors_mm)) if scored else None,
        "p95_error_mm": float(np.percentile(errors_mm, 95)) if scored else None,
        "max_error_mm": float(errors_mm.max()) if scored else None,
        "mean_steps": float(steps.mean()),
        "max_steps_taken": int(steps.max()),
        "done_fraction": float(np.mean([r["done"] for r in rows])),
        # The service's promise: done means within the tolerance by the truth. Counted, not assumed.
        "done_but_missed": int(sum(r["done"] and r["reached"] is False for r in rows)) if scored else None,
        "refused_episodes": int(sum(r["refused"] is not None for r in rows)),
        "unseen_episodes": int(sum(r["unseen"] is not None for r in rows)),
        "act_calls": int(len(latency_ms)),
        "act_latency_ms_p50": float(np.median(latency_ms)) if len(latency_ms) else None,
        "act_latency_ms_p95": float(np.percentile(latency_ms, 95)) if len(latency_ms) else None,
        "noise_warning": warnings[0] if warnings else None,
    }
    if len(sigmas):
        median = np.median(sigmas, axis=0)
        summary["vision_sigma_mm"] = {
            "target_along": float(median[0]),
            "target_across": float(median[1]),
            "tip_along": float(median[2]),
            "tip_across": float(median[3]),
        }
    return summary


def within(error: float | None, sigma: float | None, k: float = 3.0) -> bool | None:
    return None if sigma is None or error is None else bool(error <= k * sigma)


def no_calibration(reason: str) -> dict[str, Any]:
    keys = (
        "calibration_id",
        "samples_sent",
        "n_samples",
        "n_inliers",
        "residual_rms_mm",
        "calibration_weighted",
        "rotation_error_deg",
        "translation_error_mm",
        "rotation_sigma_deg",
        "translation_sigma_mm",
        "rotation_within_3_sigma",
        "translation_within_3_sigma",
    )
    return dict.fromkeys(keys) | {"calibration_error": reason}


def no_touches(touches: int) -> dict[str, Any]:
    return {
        "touches": touches,
        "touches_unreachable": None,
        "touches_unseen": None,
        "touch_median_error_mm": None,
        "touch_p95_error_mm": None,
        "touch_max_error_mm": None,
        "touch_seen_median_mm": None,
    }
