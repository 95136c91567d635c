"""``/experiments`` in-process (no worker needed): the refusals name the field and what is allowed,
unknown ids are 404, an Idempotency-Key returns its experiment, and a running experiment has no
figures yet. The grid run through the queue by real processes: tests/e2e/test_experiment_queue.py."""

from __future__ import annotations

from tests.grids import TINY_BODY


def test_refusals_name_the_field_and_what_is_allowed(client):
    def refused(body: dict) -> dict[str, str | None]:
        r = client.post("/experiments", json=body)
        assert r.status_code == 422, r.text
        return {d["field"]: d["allowed"] for d in r.json()["detail"]}

    assert "algorithms.0" in refused({"algorithms": ["a2c"]})
    assert refused({"dimensions": [4]}) == {"dimensions.0": "1 <= dimensions <= 3"}
    assert "seeds" in refused({"seeds": [0, 0]})
    assert "quik" in refused({"quik": True})
    assert refused({"quick": True, "budget": {"max_seconds": 0}}) == {
        "budget.max_seconds": "0 < max_seconds <= 604800"
    }
    # a job spec field of the base spec, with the spec's own bounds
    assert refused({"quick": True, "base_spec": {"tolerance_m": -1}}) == {
        "base_spec.tolerance_m": "0 < tolerance_m <= 0.1"
    }
    # the service's own ceilings, as POST /jobs applies them to every cell (tests: 200000 episodes)
    limits = refused({"quick": True, "budget": {"max_episodes": 300_000}})
    assert limits == {"budget.max_episodes": "max_episodes <= 200,000 (HANDEYE_MAX_EPISODES)"}
    quick = {"quick": True, "budget": {"max_episodes": 1000}}
    assert refused({**quick, "base_spec": {"warm_start": {"model_id": "0" * 32}}}) == {
        "base_spec.warm_start.model_id": None
    }
    # more cells than the queue holds (1000 by default) can never be admitted
    too_big = client.post("/experiments", json={"quick": True, "seeds": list(range(30))})
    assert too_big.status_code == 422 and "1080 cells" in too_big.json()["message"]


def test_unknown_ids_are_404_and_a_running_experiment_has_no_figures_yet(client):
    assert client.get("/experiments/" + "0" * 32).status_code == 404
    assert client.get(f"/experiments/{'0' * 32}/figures/success_shaping_dass.png").status_code == 404

    body = {**TINY_BODY, "shapings": ["dass"]}
    first = client.post("/experiments", json=body, headers={"Idempotency-Key": "exp-1"})
    assert first.status_code == 202, first.text
    again = client.post("/experiments", json=body, headers={"Idempotency-Key": "exp-1"})
    assert again.json() == first.json()  # the same experiment: no second job
    other = client.post("/experiments", json={**body, "seeds": [1]}, headers={"Idempotency-Key": "exp-1"})
    assert other.status_code == 422 and other.json()["detail"][0]["field"] == "idempotency-key"

    experiment_id = first.json()["id"]
    report = client.get(f"/experiments/{experiment_id}").json()
    assert report["status"] == "running" and report["progress"]["queued"] == 1
    assert report["cells"][0]["key"] == "ppo-dass-1d-seed0"
    assert client.get(f"/experiments/{experiment_id}/figures/success_shaping_dass.png").status_code == 409
