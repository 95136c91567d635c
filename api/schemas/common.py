"""What every body shares: strict vectors, the error bodies, the page limit.

Frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, StrictFloat

from services.robot import kinematics

# Strict numbers: FastAPI validates the parsed JSON, where lax floats would take true as 1.0.
Vec3 = tuple[StrictFloat, StrictFloat, StrictFloat]
Vec4 = tuple[StrictFloat, StrictFloat, StrictFloat, StrictFloat]

# No camera that can see a needle tip sees it 100 m away. Bounding each coordinate of a seen point
# where it is sent blames a wrong one on its own field (a tip at 1e6 m was refused as the target's
# distance from it, at 1e300 m as "inf m") and keeps every distance computed from it finite.
MAX_SEEN_DISTANCE_M = 100.0
SeenCoordinate = Annotated[StrictFloat, Field(ge=-MAX_SEEN_DISTANCE_M, le=MAX_SEEN_DISTANCE_M)]
SeenPoint = tuple[SeenCoordinate, SeenCoordinate, SeenCoordinate]


def _a_tool(tool_offset_m: list[float]) -> list[float]:
    problem = kinematics.tool_offset_problem(tool_offset_m)
    if problem:
        raise ValueError(problem)
    return tool_offset_m


# The tip the camera sees, in the flange frame (m), as a body sends it: three numbers, within reach.
ToolOffsetM = Annotated[list[StrictFloat], Field(min_length=3, max_length=3), AfterValidator(_a_tool)]


def tool_offset_field() -> Any:
    """The ``tool_offset_m`` of a body that may leave it out: the 15 cm needle."""
    return Field(
        default_factory=lambda: kinematics.TOOL_OFFSET_M.tolist(),
        description="the tip the camera sees, in the flange frame (m); default the 15 cm needle",
    )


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
