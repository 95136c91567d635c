"""Schemathesis over the service's own OpenAPI: for every operation, generated requests (valid and
not) never get a 500, and every answer (status, headers, content type, body) matches the schema.

The app runs in-process on a real SQLite file and the real Redis (a queue of the test's own), with
budget ceilings so small that nothing it accepts could be a long training job, and no worker: what
POST /jobs admits only waits in the queue, which is deleted afterwards. The registered model is a
calibrated 2-D one, so both /predict modes answer. Bounded: a few dozen
examples per operation.

Every default check runs but one: ``positive_data_acceptance`` (a schema-valid request must not be
refused). The JSON schema cannot say what the service rightly refuses with a 422: the DASS rule on
gain sequences, unit quaternions, targets outside the model's box, rules across fields, registry
look-ups of ids in bodies, and this service's own budget ceilings (the spec's defaults are above the
ones set here); docs/operations.md ("Fuzzing and properties") lists them. What the schema can state
it does: tests/api/test_openapi_constraints.py holds it and the server to the same answer."""

from __future__ import annotations

import itertools
from collections.abc import Callable

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.checks import positive_data_acceptance
from schemathesis.core.result import Ok

from api.main import create_app
from api.schemas.calibrations import _EXAMPLE_SAMPLES
from services.registration import calibration_record
from services.registry.trained_models import get_model
from services.spec import JobSpec
from tests.conftest import TINY_JOB, register_untrained_model, untrained_policy

KEY = "fuzz-key"  # with it set, schemathesis also checks that guarded operations refuse bad keys


@pytest.fixture
def app(settings):
    tiny = {
        "max_episodes": 64,
        "max_seconds": 5.0,
        "max_eval_episodes": 10,
        "max_queued_jobs": 20,
        "api_key": KEY,
    }
    app = create_app(settings.model_copy(update=tiny))
    with TestClient(app):  # runs the lifespan: database, queue and policy cache are set up
        yield app


def _known_ids(case, ids: dict[str, str]) -> None:
    """Point the ids a case carries at a real model and its job: random ids only ever reach the
    404 branch, and the rest of each request is what is worth fuzzing."""
    for where in (case.path_parameters, case.query, case.body if isinstance(case.body, dict) else None):
        for name, value in ids.items():
            if where is not None and name in where:
                where[name] = value


def _fuzz(operation, mode: GenerationMode, ids: dict[str, str]) -> Callable[[], None]:
    """The hypothesis test of one operation in one generation mode."""

    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    def fuzz(case) -> None:
        if mode is GenerationMode.POSITIVE:  # a negative case keeps its broken ids
            _known_ids(case, ids)
        case.call_and_validate(headers={"X-API-Key": KEY}, excluded_checks=[positive_data_acceptance])

    return fuzz


def test_no_500_and_every_answer_matches_the_schema(app):
    # 2-D with the calibration the worker stores, so /predict?mode=transform answers too, not 409.
    spec = JobSpec.model_validate({**TINY_JOB, "dimension": 2})
    few = app.state.settings.model_copy(update={"calibration_targets": 20, "calibration_touches": 5})
    calibration = calibration_record("fuzz", untrained_policy(spec), spec, few)
    model_id = register_untrained_model(app.state.sessions, spec.model_dump(mode="json"), calibration)
    with app.state.sessions() as session:
        model = get_model(session, model_id)
        assert model is not None
        ids = {"model_id": model_id, "job_id": model.job_id}
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    results = list(schema.get_all_operations())
    assert all(isinstance(result, Ok) for result in results), results
    operations = [result.ok() for result in results if isinstance(result, Ok)]
    assert len(operations) >= 12

    for operation, mode in itertools.product(operations, GenerationMode):
        try:
            _fuzz(operation, mode, ids)()
        except Unsatisfiable:
            # Nothing invalid to make: every parameter of this operation is a free string.
            assert mode is GenerationMode.NEGATIVE, operation.label


def test_every_calibration_format_matches_its_declared_schema(app):
    """Issue 24, 6: format=easy_handeye's YAML was declared a JSON string; schemathesis reads the
    YAML as the object it is (ST108). The three formats of a real calibration, validated."""
    client = TestClient(app)  # the fixture's lifespan is running
    answer = client.post("/calibrations", json={"samples": _EXAMPLE_SAMPLES}, headers={"X-API-Key": KEY})
    assert answer.status_code == 201, answer.text
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    operation = schema["/calibrations/{calibration_id}"]["GET"]
    for fmt in ("json", "easy_handeye", "ros2"):
        case = operation.Case(path_parameters={"calibration_id": answer.json()["id"]}, query={"format": fmt})
        case.call_and_validate(headers={"X-API-Key": KEY})


def test_the_openapi_is_ready_for_client_generators(app):
    """Issue 23: explicit, unique operationIds (method names of generated clients), examples that
    the service accepts, typed /recipes answers, and no FastAPI default HTTPValidationError (every
    422 the service sends is ValidationErrorOut)."""
    from api.schemas.predict import PredictBatchIn

    spec = app.openapi()
    operations = [op for path in spec["paths"].values() for op in path.values()]
    ids = [op["operationId"] for op in operations]
    assert len(ids) == len(set(ids)) and all("_" not in i for i in ids), ids
    assert "HTTPValidationError" not in spec["components"]["schemas"]
    for op in operations:
        if "422" in op["responses"]:
            assert op["responses"]["422"]["content"]["application/json"]["schema"]["$ref"].endswith(
                "/ValidationErrorOut"
            ), op["operationId"]
    for example in spec["components"]["schemas"]["JobSpec"]["examples"]:
        JobSpec.model_validate(example)
    for example in PredictBatchIn.model_json_schema()["examples"]:
        PredictBatchIn.model_validate(example)
    recipes = spec["paths"]["/recipes"]["get"]["responses"]["200"]["content"]["application/json"]["schema"]
    assert recipes["additionalProperties"]["$ref"].endswith("/RecipeOut")
