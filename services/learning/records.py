"""The records a training run reports, declared once: ``Progress`` while it trains (the CLI's bar,
the job's ``progress`` field, the API schema) and ``TrainMetrics`` when it ends (the registry's
``metrics``, ``metrics.json``, the benchmarks). Plain pydantic and typing: the API imports this
module without the training code."""

from __future__ import annotations

from typing import Any, Literal, TypedDict

from pydantic import BaseModel, ConfigDict, Field


class Progress(BaseModel):
    """A running job's latest report (also its last one, once it ends). Every field has a default:
    a job written by an older version, with fewer of them, still reads."""

    # Extra keys of an older or newer writer are kept and shown, not refused.
    model_config = ConfigDict(extra="allow")

    episodes: int = 0
    env_steps: int = 0
    rolling_success: float = Field(0.0, description="success of the latest 500 training episodes")
    mean_return: float = 0.0
    elapsed_s: float = 0.0
    eta_s: float | None = None
    validation_success: float | None = Field(
        None, description="the stop rule's latest check of the deterministic policy (None before it)"
    )
    validation_median_error_mm: float | None = None
    validation_sim: str | None = Field(
        None,
        description="where that check ran: 'kinematic' (the screen, every 1,024 env steps) or the "
        "job's own sim (the confirmation of a passing screen, which the stop rule judges)",
    )
    log_std: float | None = Field(None, description="our PPO's exploration log-std (None for the SB3 peers)")
    clip_fraction: float | None = Field(
        None, description="our PPO's last update: the fraction of probability ratios the clip bound"
    )
    explained_variance: float | None = Field(
        None, description="our PPO's last update: the share of the returns' variance the critic explained"
    )


StoppedBy = Literal["max_episodes", "max_seconds", "cancelled", "stop_at_success"]


class TrainMetrics(TypedDict):
    """``train(spec).metrics``: the held-out evaluation's summary (``evaluation.summarise``) and
    the run's own counts. JSON-ready; every consumer reads these keys."""

    # held-out evaluation (spec.eval_episodes targets of spec.eval_seed)
    episodes_evaluated: int
    success_rate: float
    median_error_mm: float
    p95_error_mm: float
    max_error_mm: float
    mean_steps_to_success: float | None
    unsettled_moves: int
    # the run
    train_seconds: float
    eval_seconds: float
    episodes: int
    env_steps: int
    env_steps_per_second: float
    validation_env_steps: int
    validations: int
    screen_env_steps: int
    screens: int
    stopped_by: StoppedBy | None
    validation: dict[str, Any] | None  # the stop rule's last check: a summary with its "sim"
    mean_return: float
    return_variance: float
    train_accuracy: float
    train_unsettled_moves: int
    final_rolling_success: float
    success_window: int
    algorithm: str
    dimension: int
    config: dict[str, Any]
    warm_started: bool
