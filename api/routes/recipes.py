"""``/recipes``: the named job specs a job can start from (``services/recipes.py``)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException

from api.responses import NOT_FOUND
from services.recipes import DESCRIPTIONS, RECIPES, recipe_spec

router = APIRouter(prefix="/recipes", tags=["recipes"])


@router.get("")
def list_recipes() -> dict[str, dict[str, Any]]:
    """Each recipe: what it is for, the fields it sets, and the whole job spec it makes (the body
    to POST to /jobs, with any fields changed)."""
    return {
        name: {
            "description": DESCRIPTIONS[name],
            "sets": RECIPES[name],
            "spec": recipe_spec(name).model_dump(mode="json"),
        }
        for name in RECIPES
    }


@router.get("/{name}", responses=NOT_FOUND)
def get_recipe(name: str) -> dict[str, Any]:
    """The whole job spec of one recipe: ``curl .../recipes/randomised-camera | curl -X POST
    .../jobs -H 'Content-Type: application/json' -d @-``."""
    if name not in RECIPES:
        raise HTTPException(404, f"no recipe {name!r}; the recipes are {', '.join(RECIPES)}")
    return recipe_spec(name).model_dump(mode="json")
