"""What a job kind is: the one object each kind module declares (see docs/adding-a-kind.md)."""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict


class SubmissionError(ValueError):
    """A job spec the record cannot support; becomes a 422 problem at submission.

    ``errors`` are field-level entries ``{"loc": [...], "msg": "...", "type": "..."}`` (FastAPI's shape).
    """

    def __init__(self, detail: str, errors: list[dict[str, Any]] | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.errors = errors or []


class KindParams(BaseModel):
    """Base of every kind's params model: strict types, unknown names refused (422 at submission).

    A coercion would hide a client's mistake, so values must have the JSON type the field declares:
    an integer field takes a JSON integer only (``true``, ``"3"``, ``3.5`` and also ``3.0`` are refused,
    as pydantic's strict mode does), a number field takes a JSON number (an integer such as ``2`` is a
    number; ``true`` and ``"2"`` are not), a boolean field takes ``true``/``false`` only, a string
    field a string. Names and defaults are the library function's arguments.

    At submission the model is validated with ``context={"settings": <the app's Settings>}``, so a
    validator can apply a service limit (``order_sweep``: ``SYSID_MAX_ORDER``); elsewhere (the worker,
    a notebook) there is no context.
    """

    model_config = ConfigDict(strict=True, extra="forbid")


class JobCanceled(Exception):  # noqa: N818 - a signal, not an error
    """Raised inside a job when the client canceled it; the job ends ``canceled``."""


@dataclass(frozen=True)
class RecordInfo:
    """What a submission-time validator may look at: the record's summary (no sample arrays)."""

    id: str
    n_samples: int
    dt: float
    channels: tuple[str, ...]
    summary: Mapping[str, Any]


@dataclass(frozen=True)
class Curve:
    """One named curve of a job: ``x`` and one or more series of the same length."""

    name: str
    x_label: str
    x: np.ndarray
    series: dict[str, np.ndarray]
    units: dict[str, str] = field(default_factory=dict)
    description: str = ""

    def to_npz_bytes(self) -> bytes:
        """The curve as an ``.npz`` file's bytes (how storage keeps it)."""
        labels = list(self.series)
        meta = {
            "name": self.name,
            "x_label": self.x_label,
            "labels": labels,
            "units": self.units,
            "description": self.description,
        }
        buf = io.BytesIO()
        arrays = {"x": np.asarray(self.x, dtype=np.float64)}
        for i, label in enumerate(labels):
            s = np.asarray(self.series[label], dtype=np.float64)
            if s.shape != arrays["x"].shape:
                raise ValueError(
                    f"curve {self.name!r}: series {label!r} has shape {s.shape}, x has {arrays['x'].shape}"
                )
            arrays[f"s{i}"] = s
        np.savez(buf, meta=np.array(json.dumps(meta)), **arrays)
        return buf.getvalue()

    @classmethod
    def load(cls, path: Path) -> Curve:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            series = {label: z[f"s{i}"] for i, label in enumerate(meta["labels"])}
            return cls(
                name=meta["name"],
                x_label=meta["x_label"],
                x=z["x"],
                series=series,
                units=meta.get("units") or {},
                description=meta.get("description", ""),
            )


@dataclass
class JobContext:
    """What a kind's ``compute`` gets: the record's arrays, the job's channels and params, progress."""

    job_id: str
    record_id: str
    dt: float
    t0: float
    channels: dict[str, np.ndarray]
    inputs: list[str]
    outputs: list[str]
    references: list[str]
    params: BaseModel
    report: Callable[[float, str], None] = lambda fraction, stage: None

    def matrix(self, names: Sequence[str]) -> np.ndarray:
        """The named channels as columns of an ``(n_samples, len(names))`` array."""
        if not names:
            n = len(next(iter(self.channels.values())))
            return np.empty((n, 0))
        return np.column_stack([self.channels[n] for n in names])

    @property
    def u(self) -> np.ndarray:
        """Input channels, ``(n_samples, n_inputs)``."""
        return self.matrix(self.inputs)

    @property
    def y(self) -> np.ndarray:
        """Output channels, ``(n_samples, n_outputs)``."""
        return self.matrix(self.outputs)

    @property
    def r(self) -> np.ndarray:
        """Reference channels, ``(n_samples, n_references)``."""
        return self.matrix(self.references)

    def progress(self, fraction: float, stage: str) -> None:
        """Report progress (0..1) and the current stage; raises ``JobCanceled`` if the job was canceled.

        Call it between the steps of a long computation: it is also where cancellation is noticed.
        """
        self.report(float(min(max(fraction, 0.0), 1.0)), stage)


def _no_check(
    record: RecordInfo, inputs: list[str], outputs: list[str], references: list[str], params: Any
) -> None:
    return None


def _to_dict(result: Any) -> dict[str, Any]:
    return result.to_dict()


@dataclass(frozen=True)
class JobKind:
    """A job kind, declared once in its module and listed in ``service/kinds/__init__.py``.

    Attributes
    ----------
    name : the value of ``kind`` in a job spec.
    summary : one line for ``GET /v1/kinds``.
    params_model : the ``KindParams`` subclass of ``params`` (defaults filled in, strict types, unknown
        names refused).
    inputs, outputs, references : (min, max) number of channels of each role; max ``None`` = any.
    check : submission-time validator ``(record, inputs, outputs, references, params)``; raise
        ``SubmissionError`` for what the record cannot support (length vs orders, ...).
    compute : ``(ctx: JobContext) -> result object`` — runs in the worker.
    document : ``(result) -> dict`` — the kind's part of the result document (JSON-ready); default
        ``result.to_dict()`` (the library's result objects).
    curves : ``(result, ctx) -> list[Curve]`` — the job's named curves.
    artifacts : ``(result, ctx) -> {file name: bytes}`` — binary downloads (optional).
    """

    name: str
    summary: str
    params_model: type[KindParams]
    compute: Callable[[JobContext], Any]
    curves: Callable[[Any, JobContext], list[Curve]]
    inputs: tuple[int, int | None] = (1, None)
    outputs: tuple[int, int | None] = (1, None)
    references: tuple[int, int | None] = (0, 0)
    check: Callable[..., None] = _no_check
    document: Callable[[Any], dict[str, Any]] = _to_dict
    artifacts: Callable[[Any, JobContext], dict[str, bytes]] = lambda result, ctx: {}
