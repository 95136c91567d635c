"""Learning-curve figures in the paper's form (success per window, smoothed; mean return)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

from services.spec import JobSpec

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def plot_learning_curve(curve: dict[str, Any], path: str | Path, title: str = "") -> Path:
    """Two panels: success rate per window (raw and smoothed) and mean return per window."""
    path = Path(path)
    fig, (ax_s, ax_r) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    x = curve["episode"]
    w = curve["window"]
    ax_s.plot(x, curve["success_rate"], color="tab:red", lw=0.8, alpha=0.6, label=f"per {w} episodes")
    ax_s.plot(x, curve["success_rate_smoothed"], color="tab:blue", lw=2, label="smoothed")
    ax_s.set_ylabel("success rate")
    ax_s.set_ylim(-0.02, 1.02)
    ax_s.grid(alpha=0.3)
    ax_s.legend(loc="lower right")
    ax_r.plot(x, curve["mean_return"], color="tab:red", lw=0.8, alpha=0.6, label=f"per {w} episodes")
    ax_r.plot(x, curve["mean_return_smoothed"], color="tab:blue", lw=2, label="smoothed")
    ax_r.set_ylabel("mean episode return")
    ax_r.set_xlabel("training episode")
    ax_r.grid(alpha=0.3)
    ax_r.legend(loc="lower right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def curve_title(spec: JobSpec, job_id: str | None = None) -> str:
    """What a learning-curve figure is of: the job (by id, when the service trained it, or by seed
    from the command line, where there is no id) and its algorithm and shaping."""
    s = spec.shaping
    run = f"{spec.dimension}-D {spec.algorithm}, reward {s.reward}, action {s.action}"
    return f"job {job_id}: {run}" if job_id is not None else f"{run}, seed {spec.seed}"
