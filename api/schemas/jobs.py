"""Bodies of /jobs: a job's record, its progress, a page of jobs. The job body itself is
:class:`services.spec.JobSpec`, the model the CLI's ``--spec`` reads.

Frames and units are in the field names (``_base``, ``_cam``, ``_m``)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, Field

from api.schemas.common import RowOut
from services.learning.records import Progress
from services.registry.tables import JobStatus


class JobCreated(RowOut):
    id: str
    status: JobStatus


class JobOut(RowOut):
    id: str
    status: JobStatus
    progress: Progress | None
    error: str | None = Field(description="what went wrong and what to do about it")
    model_id: str | None
    spec: dict[str, Any]
    attempt: int = Field(description="worker starts so far")
    max_attempts: int
    worker: str | None = Field(description="host:pid of the worker that ran it last")
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    heartbeat_at: datetime | None


class JobList(BaseModel):
    items: list[JobOut]
    total: int
    limit: int
    offset: int
