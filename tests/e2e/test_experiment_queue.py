"""The grid through the queue (POST /experiments, handeye experiment --queue): real Redis, real
PostgreSQL, the API and a worker as processes, the worker on a data directory of its own; its
tables equal the in-process grid's for the same seeds and specs (an episode budget, no wall-time
stop: deterministic on one machine). The refusals, in-process: tests/api/test_experiments.py."""

from __future__ import annotations

import json
import threading

import httpx
import pytest

from handeye import cli
from handeye.experiment_queue import idempotency_key
from services.learning.experiment import run_grid
from tests.grids import TINY, TINY_BODY


def _argv(out) -> list[str]:
    """``handeye experiment`` flags naming TINY (its base spec in a --spec file beside out/)."""
    spec = out.parent / "base_spec.json"
    spec.write_text(json.dumps(TINY.base_spec))
    return [
        "experiment",
        "--out",
        str(out),
        "--algorithms",
        *TINY.algorithms,
        "--shapings",
        *TINY.shapings,
        "--dimensions",
        *map(str, TINY.dimensions),
        "--seeds",
        *map(str, TINY.seeds),
        "--max-episodes",
        str(TINY.max_episodes),
        "--max-seconds",
        str(TINY.max_seconds),
        "--sim",
        TINY.sim,
        "--eval-episodes",
        str(TINY.eval_episodes),
        "--spec",
        str(spec),
        "--quiet",
    ]


@pytest.mark.slow
def test_the_grid_through_the_queue_reports_the_in_process_tables(make_service, pg_url, tmp_path):
    service = make_service(pg_url, HANDEYE_CALIBRATION_TARGETS="20", HANDEYE_CALIBRATION_TOUCHES="5")
    # The in-process grid meanwhile (its processes start while the service does).
    inline = tmp_path / "inline"
    in_process = threading.Thread(target=run_grid, args=(TINY, inline), kwargs={"progress": False})
    in_process.start()
    service.start_api()
    # The worker shares only PostgreSQL and Redis with the API: a data directory of its own.
    service.env["HANDEYE_DATA_DIR"] = str(tmp_path / "worker-data")
    service.start_worker()
    base = service.base_url
    out = tmp_path / "queued"

    # The CLI's key: the command below follows this experiment instead of queueing it again.
    key = idempotency_key(TINY_BODY, out)
    posted = httpx.post(f"{base}/experiments", json=TINY_BODY, headers={"Idempotency-Key": key}, timeout=30)
    assert posted.status_code == 202, posted.text
    created = posted.json()
    assert posted.headers["Location"] == f"/experiments/{created['id']}"
    assert created["cells"] == len(TINY.cells()) == len(created["job_ids"])
    report = httpx.get(f"{base}/experiments/{created['id']}", timeout=30).json()
    assert report["progress"]["total"] == len(TINY.cells())
    assert sum(report["progress"][s] for s in ("queued", "running", "succeeded", "failed", "cancelled")) == 2
    assert [c["job_id"] for c in report["cells"]] == created["job_ids"]
    if report["status"] == "running":
        assert report["tables"] is None and report["figures"] is None
        figure = httpx.get(f"{base}/experiments/{created['id']}/figures/success_shaping_dass.png")
        assert figure.status_code in (200, 409)  # 409 while the last job runs
    # every cell is an ordinary job
    job = httpx.get(f"{base}/jobs/{created['job_ids'][0]}").json()
    assert job["spec"]["budget"]["max_episodes"] == TINY.max_episodes

    assert cli.main(_argv(out) + ["--queue", "--api", base]) == 0
    report = httpx.get(f"{base}/experiments/{created['id']}", timeout=30).json()
    assert report["status"] == "finished", report
    assert report["progress"]["succeeded"] == 2, (report, service.tail("worker0"))
    assert len(httpx.get(f"{base}/jobs", params={"limit": 500}).json()["items"]) == 2  # not queued twice

    in_process.join(timeout=120)
    assert (out / "tables.md").read_text() == (inline / "tables.md").read_text()
    assert report["tables_markdown"] == (inline / "tables.md").read_text()
    ppo = report["tables"]["tables"][0]
    assert ppo["title"] == "Table 2 shape: ppo, accuracy by shaping" and ppo["values"][0][0]["n"] == 1
    names = sorted(p.name for p in (inline / "figures").iterdir())
    assert sorted(p.name for p in (out / "figures").iterdir()) == names
    assert sorted(f"{f['name']}.png" for f in report["figures"]) == names
    assert (out / "figures" / names[0]).read_bytes().startswith(b"\x89PNG")
