"""Bodies of /recipes: the named job specs a job can start from (services/recipes.py)."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field

from services.spec import JobSpec


class RecipeOut(BaseModel):
    description: str = Field(description="what the recipe is for")
    sets: dict[str, Any] = Field(description="the job-spec fields it sets (the rest are the defaults)")
    spec: JobSpec = Field(description="the whole job spec it makes: the body to POST to /jobs")
