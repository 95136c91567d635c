"""The checks a job spec passes before it is admitted, beyond the spec's own validation: the
service's ceilings, a target box the arm can reach, a warm start it can load. ``POST /jobs`` runs
them on its spec and ``POST /experiments`` on every cell's, so a grid's job is refused exactly
where the same job posted alone would be; each raises FastAPI's ``RequestValidationError``
(a 422 naming the field)."""

from __future__ import annotations

from fastapi.exceptions import RequestValidationError
from sqlalchemy.orm import Session

from api.errors import field_error, invalid
from services.learning.policy import policy_file_problem
from services.learning.warm_start import warm_start_problem
from services.registry.tables import Model
from services.registry.trained_models import (
    SpecUnreadable,
    WeightsCorrupt,
    get_model,
    load_weights,
    model_spec,
)
from services.settings import Settings
from services.spec import JobSpec
from services.task.env import box_out_of_reach


def check_job(session: Session, spec: JobSpec, settings: Settings) -> None:
    """Every check below, in the order ``POST /jobs`` has always run them."""
    _check_limits(spec, settings)
    _check_reachable(spec)
    _check_warm_start(session, spec)


def _check_limits(spec: JobSpec, settings: Settings) -> None:
    """The service's own ceilings on a spec, reported like the spec's own validation errors."""
    limits = (
        ("budget", "max_episodes", spec.budget.max_episodes, settings.max_episodes, "HANDEYE_MAX_EPISODES"),
        ("budget", "max_seconds", spec.budget.max_seconds, settings.max_seconds, "HANDEYE_MAX_SECONDS"),
        ("eval_episodes", None, spec.eval_episodes, settings.max_eval_episodes, "HANDEYE_MAX_EVAL_EPISODES"),
    )
    errors = []
    for group, name, value, ceiling, env in limits:
        if value > ceiling:
            loc = ("body", group, name) if name else ("body", group)
            errors.append(
                field_error(
                    loc,
                    f"Input should be less than or equal to {_number(ceiling)}, this service's "
                    f"limit ({env}); got {_number(value)}",
                    "less_than_equal",
                    bound=f"{name or group} <= {_number(ceiling)} ({env})",
                )
            )
    if errors:
        raise RequestValidationError(errors)


def _number(value: float) -> str:
    """1,048,576 for an int (not 1.04858e+06), the shortest exact form for a float."""
    return f"{value:,}" if isinstance(value, int) else f"{value:g}"


def _check_reachable(spec: JobSpec) -> None:
    """A target box the arm cannot reach fails here with the arm, the corner and the reason, not in
    the worker: the spec's own box, or the paper's box on the arm's placement for it (every UR10 and
    UR10e box; services/robot/workspace.py says which the smaller arms reach)."""
    if spec.target_box_m is None and spec.robot == "ur10" and spec.kinematics is None:
        return  # the paper's arm on the paper's boxes: the base was placed for all of them
    problem = box_out_of_reach(spec)
    if not problem:
        return
    arm = spec.arm()
    if spec.target_box_m is not None:
        field, msg = (
            "target_box_m",
            (
                f"the {arm.label} cannot reach this target box with the needle vertical: {problem} "
                "(base frame)"
            ),
        )
    else:
        field, msg = (
            "robot",
            (
                f"the {arm.label} cannot work the paper's {spec.dimension}-D box with the needle vertical: "
                f"{problem} (base frame, on its placement for that box); give target_box_m, a box "
                f"within its {arm.reach_m:g} m reach, or another dimension"
            ),
        )
    raise invalid(("body", field), msg)


def _check_warm_start(session: Session, spec: JobSpec) -> None:
    """A warm start must name a registered model of ours whose network this job can load."""
    if spec.warm_start is None:
        return
    model_id = spec.warm_start.model_id
    problem = _warm_start_problem(session, get_model(session, model_id), model_id, spec)
    if problem:
        raise invalid(("body", "warm_start", "model_id"), problem)


def _warm_start_problem(session: Session, model: Model | None, model_id: str, spec: JobSpec) -> str | None:
    if model is None:
        return f"no model with id {model_id!r} is registered (GET /models lists them)"
    try:
        source = model_spec(model)
    except SpecUnreadable as exc:
        return str(exc)
    problem = warm_start_problem(source, spec)
    if problem:
        return f"model {model_id}: {problem}"
    try:  # the worker would load them; corrupt weights fail the job there, so refuse them here
        weights = load_weights(session, model)
    except WeightsCorrupt as exc:
        return f"cannot warm-start from it: {exc}"
    # A hash that matches proves only that the bytes are the ones stored: not that they are a policy.
    not_a_policy = policy_file_problem(weights, model.spec)
    if not_a_policy:
        return (
            f"cannot warm-start from model {model_id}: its stored weights are not a policy file "
            f"({not_a_policy})"
        )
    return None
