"""``/recipes``: the named job specs a job can start from (``services/recipes.py``)."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from api.errors import quoted
from api.responses import INVALID, NOT_FOUND
from api.schemas.recipes import RecipeOut
from services.recipes import DESCRIPTIONS, RECIPES, recipe_spec
from services.spec import JobSpec

router = APIRouter(prefix="/recipes", tags=["recipes"])


@router.get("")
def list_recipes() -> dict[str, RecipeOut]:
    """Each recipe: what it is for, the fields it sets, and the whole job spec it makes (the body
    to POST to /jobs, with any fields changed)."""
    return {
        name: RecipeOut(description=DESCRIPTIONS[name], sets=RECIPES[name], spec=recipe_spec(name))
        for name in RECIPES
    }


@router.get("/{name}", responses={**NOT_FOUND, **INVALID})
def get_recipe(name: str) -> JobSpec:
    """The whole job spec of one recipe: ``curl .../recipes/randomised-camera | curl -X POST
    .../jobs -H 'Content-Type: application/json' -d @-``."""
    if name not in RECIPES:
        raise HTTPException(404, f"no recipe {quoted(name)}; the recipes are {', '.join(RECIPES)}")
    return recipe_spec(name)
