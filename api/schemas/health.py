"""The body of /healthz.

Frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

from pydantic import BaseModel, Field


class Check(BaseModel):
    ok: bool
    detail: str


class Health(BaseModel):
    status: str = Field(description="ok when the database and Redis both answer")
    database: Check
    redis: Check
