"""Request and response models of the HTTP API (the OpenAPI contract is generated from these)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

JobStatus = Literal["queued", "running", "succeeded", "failed", "canceled"]


class ChannelSummary(BaseModel):
    name: str
    unit: str | None = None
    min: float
    max: float
    mean: float
    std: float


class RecordSummary(BaseModel):
    id: str
    name: str | None = None
    n_samples: int
    dt: float = Field(description="Sample time in seconds.")
    t0: float = Field(description="Time of the first sample in seconds.")
    duration_s: float
    channels: list[ChannelSummary]
    metadata: dict[str, Any] = Field(default_factory=dict)
    source_format: Literal["json", "csv", "mcap"]
    resampled: bool = Field(
        False, description="True if non-uniform timestamps were interpolated (resample=linear)."
    )
    created_at: str
    links: dict[str, str] = Field(default_factory=dict)


class RecordPage(BaseModel):
    items: list[RecordSummary]
    next_page_token: str | None = Field(
        None, description="Pass as page_token for the next page; absent at the end."
    )


class RecordData(BaseModel):
    name: str | None = None
    dt: float
    t0: float
    channels: dict[str, list[float]]
    units: dict[str, str] = Field(default_factory=dict)
    metadata: dict[str, Any] = Field(default_factory=dict)


class JobSpec(BaseModel):
    """What to run: a kind on some channels of a record."""

    model_config = ConfigDict(extra="forbid")
    kind: str = Field(description="Job kind, e.g. order_sweep (GET /v1/kinds lists them).")
    record_id: str
    inputs: list[str] = Field(default_factory=list, description="Input channel names.")
    outputs: list[str] = Field(default_factory=list, description="Output channel names.")
    references: list[str] = Field(default_factory=list, description="Reference channel names (closed loop).")
    params: dict[str, Any] = Field(
        default_factory=dict,
        description="The kind's parameters (GET /v1/kinds; defaults filled in). Types are strict: an "
        "integer parameter takes a JSON integer (not true, \"3\", 3.5 or 3.0), a number a JSON number "
        "(2 is one; true and \"2\" are not), a boolean true or false; unknown names are refused (422).",
    )


class BatchSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    jobs: list[JobSpec] = Field(min_length=1)


class Progress(BaseModel):
    fraction: float = Field(ge=0, le=1)
    stage: str


class JobView(BaseModel):
    id: str
    kind: str
    record_id: str
    inputs: list[str]
    outputs: list[str]
    references: list[str]
    params: dict[str, Any]
    status: JobStatus
    progress: Progress
    created_at: str
    updated_at: str
    started_at: str | None = None
    finished_at: str | None = None
    attempt: int = Field(
        description="1 for the first run; higher after a worker died and the job was re-run."
    )
    error: dict[str, Any] | None = Field(None, description="A problem document when status is failed.")
    cancel_requested: bool = False
    elapsed_s: float | None = None
    curves: list[str] = Field(default_factory=list)
    artifacts: list[str] = Field(default_factory=list)
    links: dict[str, str] = Field(default_factory=dict)


class JobPage(BaseModel):
    items: list[JobView]
    next_page_token: str | None = None


class BatchResult(BaseModel):
    jobs: list[JobView]


class CurveInfo(BaseModel):
    name: str
    x_label: str
    series: list[str]
    n_points: int
    units: dict[str, str] = Field(default_factory=dict)
    description: str = ""
    href: str


class CurveList(BaseModel):
    job_id: str
    curves: list[CurveInfo]


class CurveData(BaseModel):
    name: str
    x_label: str
    x: list[float | None]
    series: dict[str, list[float | None]]
    units: dict[str, str] = Field(default_factory=dict)
    n_points: int = Field(description="Points returned (after thinning).")
    n_points_total: int = Field(description="Points stored.")
    description: str = ""


class ArtifactList(BaseModel):
    job_id: str
    artifacts: list[dict[str, Any]]


class KindInfo(BaseModel):
    name: str
    summary: str
    inputs: list[int | None]
    outputs: list[int | None]
    references: list[int | None]
    params_schema: dict[str, Any]


class Health(BaseModel):
    status: str
    checks: dict[str, str] = Field(default_factory=dict)
