"""Recipes: named job specs, listed by the API and used by the CLI, the body merged over them."""

import json

from handeye.arguments import spec_from_args
from handeye.cli import build_parser
from services.recipes import RECIPES, merged, recipe_spec
from services.spec import JobSpec


def test_every_recipe_is_a_valid_spec_and_the_randomised_one_randomises():
    for name in RECIPES:
        assert isinstance(recipe_spec(name), JobSpec)
    randomised = recipe_spec("randomised-camera")
    assert randomised.camera.randomise is not None
    assert (randomised.camera.randomise.rotation_deg, randomised.camera.randomise.position_m) == (20.0, 0.1)
    assert randomised.tolerance_m == 0.002
    assert recipe_spec("fixed-camera") == JobSpec()
    pixel = recipe_spec("pixel-cell")  # what the pixel benchmarks train, for a marker camera's cell
    assert pixel.camera.randomise is not None
    assert (pixel.camera.randomise.rotation_deg, pixel.camera.randomise.position_m) == (15.0, 0.08)
    assert (pixel.tolerance_m, pixel.camera.noise_mm, pixel.budget.max_seconds) == (0.005, 0.5, 900.0)


def test_a_body_is_merged_over_the_recipe_key_by_key():
    spec = recipe_spec("randomised-camera", {"camera": {"noise_mm": 0.5}, "dimension": 2})
    assert spec.dimension == 2 and spec.camera.noise_mm == 0.5
    assert spec.camera.randomise is not None  # kept: the body set a sibling, not the whole camera
    assert merged({"a": {"b": 1, "c": 2}}, {"a": {"c": 3}, "d": 4}) == {"a": {"b": 1, "c": 3}, "d": 4}


def test_api_lists_the_recipes_and_serves_each_spec(client):
    listing = client.get("/recipes").json()
    assert set(listing) == set(RECIPES)
    spec = client.get("/recipes/randomised-camera").json()
    assert spec == listing["randomised-camera"]["spec"]
    assert JobSpec.model_validate(spec).camera.randomise is not None
    missing = client.get("/recipes/nope")
    assert missing.status_code == 404 and "randomised-camera" in missing.json()["detail"]


def test_cli_train_starts_from_the_recipe_and_the_spec_file_wins(tmp_path):
    spec_file = tmp_path / "job.json"
    spec_file.write_text(json.dumps({"camera": {"randomise": {"rotation_deg": 5.0}}}))
    args = build_parser().parse_args(
        ["train", "--recipe", "randomised-camera", "--spec", str(spec_file), "--out", str(tmp_path / "o")]
    )
    spec = spec_from_args(args)
    assert spec.camera.randomise is not None
    assert spec.camera.randomise.rotation_deg == 5.0 and spec.camera.randomise.position_m == 0.1
    assert spec.budget.max_seconds == RECIPES["randomised-camera"]["budget"]["max_seconds"]


def test_a_recipe_as_served_is_a_job_body_the_api_takes(client):
    spec = client.get("/recipes/randomised-camera").json()
    spec["budget"]["max_episodes"] = 64  # the test service's ceiling is below the default's 2^20
    job = client.post("/jobs", json=spec)
    assert job.status_code == 202, job.text
    assert client.get(f"/jobs/{job.json()['id']}").json()["spec"]["tolerance_m"] == 0.002
    assert client.post(f"/jobs/{job.json()['id']}/cancel").status_code == 200
