"""Named job specs: the settings a calibration job starts from, chosen by measurement.

A recipe is a partial job spec; the body of ``POST /jobs`` (or ``handeye train --spec``) is merged
over it, key by key, so a recipe is a starting point, not a mode. ``GET /recipes`` lists them and
``handeye train --recipe NAME`` uses one. Their figures are in BENCHMARKS.md.
"""

from __future__ import annotations

from typing import Any

from services.spec import JobSpec

RECIPES: dict[str, dict[str, Any]] = {
    # The paper's task: one camera placement, the one in the spec.
    "fixed-camera": {},
    # What a real cell needs: a model that reaches targets for a camera placement it never saw,
    # within +-20 deg about each camera axis and +-10 cm along each base axis of the nominal pose
    # (the spec's camera), so that POST /models/{id}/act can drive a robot whose camera pose is
    # unknown. The stop rule judges it on validation episodes with random placements.
    # The default 2 mm tolerance matters most here: the policy cannot tell the placement from one
    # sighting, so it closes in over several steps; episodes that end at 5 mm stop it wherever it
    # first gets within 5 mm (median ~3.5 mm, no budget we tried got it under 2), while at 2 mm it
    # learns to finish the approach: 0.99 at 2 mm, so median <= 2 mm (BENCHMARKS.md).
    # Stop at 0.995, not 0.99: each validation episode has a placement of its own, so a corner of
    # the range the policy has not learned is a few failures among 300; at 0.99 one seed of three
    # stopped with a placement at 0.40 (0.988 on 200 unseen placements), at 0.995 its worst was 0.75.
    "randomised-camera": {
        "camera": {"randomise": {"rotation_deg": 20.0, "position_m": 0.1}},
        "budget": {"max_seconds": 300.0, "stop_at_success": 0.995},
    },
    # A cell that sees through markers (handeye drive --camera ...): the model behind the pixel
    # benchmarks (benchmarks/bench_pixels.py, bench_pixels_planned.py). Placements within +-15 deg
    # / +-8 cm, 0.5 mm of camera noise (a marker sighting's, across and along, is of that order) and
    # a 5 mm tolerance, which a marker camera's depth noise can still certify. At 5 mm the stop
    # rule's 2 mm median never holds, so the budget ends it: 900 s; on the planned path (reach
    # through a calibration) the policy only drives a target the calibration cannot, and 120 s
    # reached 200 of 200 at 1.03 moves a target (BENCHMARKS.md, "The whole cell from pixels").
    "pixel-cell": {
        "camera": {"randomise": {"rotation_deg": 15.0, "position_m": 0.08}, "noise_mm": 0.5},
        "tolerance_m": 0.005,
        "budget": {"max_seconds": 900.0},
    },
}

DESCRIPTIONS: dict[str, str] = {
    "fixed-camera": "the camera at the spec's pose; the default job",
    "randomised-camera": "camera placements +-20 deg / +-10 cm around the spec's pose, 2 mm, for /act "
    "and handeye drive on a cell whose camera pose is unknown",
    "pixel-cell": "a cell seen through markers (handeye drive --camera rendered, opencv:, realsense): "
    "placements +-15 deg / +-8 cm, 0.5 mm of noise, 5 mm, 900 s; the pixel benchmarks' model",
}


def merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` merged into ``base``: objects key by key, anything else replaced."""
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merged(out[key], value)
        else:
            out[key] = value
    return out


def recipe_spec(name: str, over: dict[str, Any] | None = None) -> JobSpec:
    """The job spec of recipe ``name`` with ``over`` (a partial spec) merged over it."""
    if name not in RECIPES:
        raise KeyError(f"no recipe {name!r}; the recipes are {', '.join(RECIPES)}")
    return JobSpec.model_validate(merged(RECIPES[name], over or {}))
