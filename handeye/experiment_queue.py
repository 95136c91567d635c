"""``handeye experiment --queue``: the grid submitted to a running service, then its report.

The grid is the one ``handeye experiment`` would run in-process (the same preset and flags); its
body for ``POST /experiments`` lists every knob, and its ``Idempotency-Key`` is derived from the
body and the ``--out`` directory, so running the same command again (after Ctrl-C, a lost
connection) follows the same experiment instead of queueing it twice, as the in-process grid
resumes from its results file. Once every job has ended it writes ``tables.md``, ``figures/``
and ``experiment.json`` (the final ``GET /experiments/{id}``) under ``--out``.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import httpx

from api.schemas.experiments import grid_body
from services.cell.client import ServiceError
from services.learning.experiment import Grid

POLL_S = 2.0
TIMEOUT_S = 30.0


def idempotency_key(body: dict[str, Any], out: Path) -> str:
    """The key of this grid written to this directory: the same command, the same experiment."""
    text = json.dumps({"out": str(out.resolve()), "grid": body}, sort_keys=True)
    return "handeye-experiment-" + hashlib.sha256(text.encode()).hexdigest()


def _checked(response: httpx.Response) -> dict[str, Any]:
    if response.status_code >= 400:
        raise ServiceError.from_response(response)
    return response.json()


def run_on_service(
    grid: Grid, api: str, api_key: str | None, out: Path, progress: bool = True, poll_s: float = POLL_S
) -> dict[str, Any]:
    """Submit ``grid`` to the service at ``api``, show its progress until the last job ends, write
    the report under ``out``; returns the final ``GET /experiments/{id}`` answer. Raises
    :class:`ServiceError` (the service's own message, or the URL that did not answer)."""
    from tqdm import tqdm

    body = grid_body(grid)
    headers = {"Idempotency-Key": idempotency_key(body, out)}
    if api_key:
        headers["X-API-Key"] = api_key
    with httpx.Client(base_url=api.rstrip("/"), headers=headers, timeout=TIMEOUT_S) as client:
        try:
            created = _checked(client.post("/experiments", json=body))
            bar = tqdm(total=created["cells"], unit="run", disable=not progress, dynamic_ncols=True)
            while True:
                report = _checked(client.get(f"/experiments/{created['id']}"))
                counts = report["progress"]
                bar.n = counts["succeeded"] + counts["failed"] + counts["cancelled"]
                bar.set_postfix_str(
                    f"{counts['running']} running, {counts['queued']} queued, {counts['failed']} failed"
                )
                bar.refresh()
                if report["status"] == "finished":
                    break
                time.sleep(poll_s)
            bar.close()
            figures = out / "figures"
            figures.mkdir(parents=True, exist_ok=True)
            for figure in report["figures"]:
                answer = client.get(figure["url"])
                if answer.status_code >= 400:
                    raise ServiceError.from_response(answer)
                (figures / f"{figure['name']}.png").write_bytes(answer.content)
        except httpx.TransportError as exc:
            raise ServiceError(f"the service at {api} did not answer ({type(exc).__name__}: {exc})") from None
    (out / "tables.md").write_text(report["tables_markdown"])
    (out / "experiment.json").write_text(json.dumps(report, indent=1))
    return report
