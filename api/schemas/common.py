"""What every body shares: strict vectors, the error bodies, the page limit.

Frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, StrictFloat

# Strict numbers: FastAPI validates the parsed JSON, where lax floats would take true as 1.0.
Vec3 = tuple[StrictFloat, StrictFloat, StrictFloat]
Vec4 = tuple[StrictFloat, StrictFloat, StrictFloat, StrictFloat]

# Page offsets stop at the largest INTEGER every database binds (SQLite: signed 64-bit).
MAX_OFFSET = 2**63 - 1


class RowOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class FieldError(BaseModel):
    field: str = Field(description="dotted path of the offending field, e.g. camera.quaternion_wxyz")
    msg: str
    type: str
    loc: list[str | int] = Field(description="the path with its origin: body, query or header")
    allowed: str | None = Field(None, description="the field's allowed values, when it has bounds")


class ValidationErrorOut(BaseModel):
    message: str
    detail: list[FieldError]


class ErrorOut(BaseModel):
    detail: str
