"""What a job kind is: the one object each kind module declares (see docs/adding-a-kind.md)."""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from isal.isal_zlib import crc32  # zlib's CRC-32, ~3x as fast (ISA-L)
from numpy.lib import format as npy_format
from pydantic import BaseModel, ConfigDict

COMPUTE_START, COMPUTE_SHARE = 0.05, 0.75  # a kind's 0..1 is the job's 0.05..0.8 (worker/tasks.py)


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
    """What a submission-time validator may look at: the record's summary (no sample arrays).

    ``n_samples`` is what the kind will be fitted on (the estimation part when the job splits the record);
    ``validation`` the job's validation plan (``None`` without validation data).
    """

    id: str
    n_samples: int
    dt: float
    channels: tuple[str, ...]
    summary: Mapping[str, Any]
    validation: Mapping[str, Any] | None = None


@functools.lru_cache(maxsize=256)
def _npy_header(dtype: str, shape: tuple[int, ...]) -> tuple[bytes, int]:
    """The ``.npy`` (format 1.0) header ``np.save`` writes for a C-ordered array of this dtype and shape,
    and its CRC-32."""
    buf = io.BytesIO()
    npy_format.write_array_header_1_0(
        buf, {"descr": npy_format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False, "shape": shape})
    header = buf.getvalue()
    return header, crc32(header)


@functools.lru_cache(maxsize=256)
def _curve_meta(name: str, x_label: str, labels: tuple[str, ...], units: tuple[tuple[str, str], ...],
                description: str) -> np.ndarray:
    """A curve's ``meta`` entry: its JSON as a 0-d string array, made once per kind of curve (read-only;
    every job of a kind stores the same few)."""
    meta = np.array(json.dumps({"name": name, "x_label": x_label, "labels": list(labels),
                                "units": dict(units), "description": description}))
    meta.flags.writeable = False
    return meta


# zip records of a stored entry: local header (version 2.0, no flags, stored, 1980-01-01 00:00, crc, sizes,
# name length, no extra) and its central directory entry (the same plus the local header's offset)
_LOCAL = struct.Struct("<IHHHHHIIIHH")
_CENTRAL = struct.Struct("<IHHHHHHIIIHHHHHII")


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    """What ``np.savez`` writes for ``arrays`` (an uncompressed zip of ``<name>.npy`` files, read back by
    ``np.load``), without ``zipfile``'s per-entry cost: a job stores a few dozen small arrays."""
    parts, central, offset = [], [], 0
    for key, a in arrays.items():
        # the header and the array's own buffer go into the one final join (no per-entry copies)
        header, header_crc = _npy_header(a.dtype.str, a.shape)
        data = np.ascontiguousarray(a)  # a 0-d array comes back 1-d: the header keeps its own shape
        name = f"{key}.npy".encode()
        crc, size = crc32(data, header_crc), len(header) + data.nbytes
        local = _LOCAL.pack(0x04034B50, 20, 0, 0, 0, 0x21, crc, size, size, len(name), 0)
        central.append(_CENTRAL.pack(0x02014B50, 20, 20, 0, 0, 0, 0x21, crc, size, size, len(name), 0, 0, 0,
                                     0, 0, offset) + name)
        parts += [local, name, header, data]
        offset += len(local) + len(name) + size
    if offset >= 0xFFFFFFFF:  # beyond the plain zip format's 4 GiB: zipfile writes the zip64 records
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()
    directory = b"".join(central)
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(central), len(central), len(directory), offset, 0)
    return b"".join([*parts, directory, end])


def time_grid(t0: float, dt: float, first: int, n: int) -> np.ndarray:
    """Sample times ``t0 + dt * k`` for ``k = first .. first + n - 1`` (float64), computed as a record's
    time axis is (``t0 + dt * np.arange(N)``), so a slice of that axis comes back bit for bit (the integers
    are exact in float64, and ``k * dt`` and ``t0 + x`` round alike in either order: one array, in place).
    The operations of ``sysid.arx``'s time axis, not imported from it: the API does not load ``sysid``."""
    t = np.arange(first, first + n, dtype=np.float64)
    np.multiply(t, dt, out=t)
    np.add(t, t0, out=t)
    return t


@dataclass(frozen=True)
class Curve:
    """One named curve of a job: ``x`` and one or more series of the same length.

    ``x_grid`` ``(t0, dt, first)``: ``x`` is ``time_grid(t0, dt, first, len(x))`` (samples of a record's
    time axis); it is then stored as those numbers instead of the array, and ``load`` gives the same
    values back. A grid that does not give ``x`` exactly is ignored (``x`` is stored).
    """

    name: str
    x_label: str
    x: np.ndarray
    series: dict[str, np.ndarray]
    units: dict[str, str] = field(default_factory=dict)
    description: str = ""
    x_grid: tuple[float, float, int] | None = None

    def to_npz_bytes(self) -> bytes:
        """The curve as an ``.npz`` file's bytes (how storage keeps it)."""
        labels = list(self.series)
        x = np.asarray(self.x, dtype=np.float64)
        arrays = {"meta": _curve_meta(self.name, self.x_label, tuple(labels), tuple(self.units.items()),
                                      self.description)}
        grid = self.x_grid
        if grid is not None and x.ndim == 1 and np.array_equal(time_grid(*grid, x.size), x):
            # a few bytes instead of 8 per sample (a time axis is a third or more of a job's outputs)
            arrays["x_grid"] = np.array([grid[0], grid[1], grid[2], x.size], dtype=np.float64)
        else:
            arrays["x"] = x
        for i, label in enumerate(labels):
            s = np.asarray(self.series[label], dtype=np.float64)
            if s.shape != x.shape:
                raise ValueError(
                    f"curve {self.name!r}: series {label!r} has shape {s.shape}, x has {x.shape}"
                )
            arrays[f"s{i}"] = s
        return _npz_bytes(arrays)

    @classmethod
    def load(cls, path: Path) -> Curve:
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            series = {label: z[f"s{i}"] for i, label in enumerate(meta["labels"])}
            if "x_grid" in z.files:
                t0, dt, first, n = z["x_grid"].tolist()
                x = time_grid(t0, dt, int(first), int(n))
            else:
                x = z["x"]
            return cls(
                name=meta["name"],
                x_label=meta["x_label"],
                x=x,
                series=series,
                units=meta.get("units") or {},
                description=meta.get("description", ""),
            )


@dataclass(frozen=True)
class ValidationData:
    """The job's validation part: the same channels on other samples (a split or another record)."""

    channels: dict[str, np.ndarray]
    t0: float
    horizon: int
    source: dict[str, Any]

    def matrix(self, names: Sequence[str]) -> np.ndarray:
        """The named channels as columns of an ``(n_samples, len(names))`` array."""
        return np.column_stack([self.channels[n] for n in names])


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
    validation: ValidationData | None = None

    def with_validation(
        self,
        plan: Mapping[str, Any] | None,
        load: Callable[[str], tuple[dict[str, np.ndarray], Mapping[str, Any]]],
    ) -> JobContext:
        """This context cut to the estimation part, with the validation part of ``plan`` attached.

        Parameters
        ----------
        plan : mapping or None
            The job document's ``validation`` (``record_id``, ``split_index``, ``horizon``; see
            ``service.submission``): ``split_index`` None means another record.
        load : callable
            ``record_id -> (channel arrays, summary)``.

        Returns
        -------
        JobContext
        """
        if not plan:
            return self
        names = [*self.inputs, *self.outputs, *self.references]
        split = plan.get("split_index")
        if split is None:
            arrays, summary = load(plan["record_id"])
            vdata = ValidationData({n: np.asarray(arrays[n]) for n in names}, float(summary["t0"]),
                                   int(plan.get("horizon", 1)), {"record_id": plan["record_id"]})
            est = self
        else:
            vdata = ValidationData({n: self.channels[n][split:] for n in names}, self.t0 + split * self.dt,
                                   int(plan.get("horizon", 1)),
                                   {"record_id": self.record_id, "split_index": int(split),
                                    "start_time": self.t0 + split * self.dt})
            est = dataclasses.replace(self, channels={n: a[:split] for n, a in self.channels.items()})
        return dataclasses.replace(est, validation=vdata)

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
        """Report the computation's progress (0..1) and stage; raises ``JobCanceled`` if the job was canceled.

        Call it between the steps of a long computation: it is also where cancellation is noticed. The
        job shows ``fraction`` as 0.05..0.8 of its whole run (the worker loads the record before, and
        builds curves and writes results after), so the job's fraction never goes back.
        """
        self.report(COMPUTE_START + COMPUTE_SHARE * float(min(max(fraction, 0.0), 1.0)), stage)


def _no_check(
    record: RecordInfo, inputs: list[str], outputs: list[str], references: list[str], params: Any
) -> None:
    return None


def _to_dict(result: Any) -> dict[str, Any]:
    return result.to_dict()


class Validated:
    """A kind's result with the validation of its model(s) (what a kind with ``model_of`` computes).

    Attribute access falls through to the kind's own result, so code written for that keeps working.
    """

    def __init__(
        self,
        result: Any,
        models: dict[str, Any],
        validation: dict[str, Any] | None,
        source: dict[str, Any] | None = None,
    ) -> None:
        self.result = result
        self.models = models
        self.validation = validation
        self.source = source

    def __getattr__(self, name: str) -> Any:
        try:
            result = self.__dict__["result"]
        except KeyError:  # not yet initialised (e.g. while unpickling)
            raise AttributeError(name) from None
        return getattr(result, name)


def _suffix(names: Sequence[str], i: int) -> str:
    return "" if len(names) == 1 else f"_out{i}"


def _as_models(models: Any, outputs: Sequence[str]) -> dict[str, Any]:
    if models is None:
        return {}
    return dict(models) if isinstance(models, Mapping) else {outputs[0]: models}


def _validate_models(models: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    from sysid.validation import validate

    v = ctx.validation
    assert v is not None
    u = v.matrix(ctx.inputs)
    return {name: validate(model, u if u.shape[1] > 1 else u[:, 0], v.channels[name], k=v.horizon, t0=v.t0,
                           dt=ctx.dt)
            for name, model in models.items()}


def model_document(models: dict[str, Any], ctx: JobContext) -> dict[str, Any]:
    """The downloadable model document of a job (``GET /v1/jobs/{id}/model``): one entry per output.

    An ARX model gives its ``to_dict()`` (``a``, ``b``, ``delay``, offsets, ``dt``) plus the state-space
    form; a ``scipy.signal`` ``lti``/``dlti`` its ``num``/``den``.
    """
    from sysid._jsonable import jsonable

    out = []
    for name, model in models.items():
        entry: dict[str, Any] = {"output": name, "inputs": list(ctx.inputs)}
        plain = getattr(model, "arx_model", None) if hasattr(model, "to_ss") else None
        if plain is not None:  # a fitted model (ArxFit): its plain model, built once (hasattr builds it too)
            model = plain
        if hasattr(model, "to_ss"):
            A, B, C, D = model.to_ss()
            entry.update({"type": "arx", **model.to_dict(),
                          "state_space": {"A": A, "B": B, "C": C, "D": D, "dt": model.dt}})
        else:
            import scipy.signal

            tf = model.to_tf() if hasattr(model, "to_tf") else model
            continuous = isinstance(tf, scipy.signal.lti)
            entry.update({"type": "transfer_function", "domain": "continuous" if continuous else "discrete",
                          "num": np.atleast_1d(tf.num), "den": np.atleast_1d(tf.den),
                          "dt": None if continuous else tf.dt,
                          "u_offset": getattr(model, "u_offset", 0.0),
                          "y_offset": getattr(model, "y_offset", 0.0)})
        out.append(entry)
    return jsonable({"job_id": ctx.job_id, "record_id": ctx.record_id, "models": out})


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
    model_of : ``(result) -> model`` or ``{output name: model}`` (optional). A kind that names its model
        gets the common validation part: with validation data (``ctx.validation``) the model is judged on
        it (``sysid.validation.validate``), the document gains ``validation`` and the curves ``compare``
        and ``validation_residuals``; and the job stores the model document ``model.json``
        (``GET /v1/jobs/{id}/model``). ``compute`` then returns a :class:`Validated`.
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
    model_of: Callable[[Any], Any] | None = None

    def __post_init__(self) -> None:
        if self.model_of is None:
            return
        compute, document, curves, artifacts, model_of = (
            self.compute, self.document, self.curves, self.artifacts, self.model_of)

        def compute_validated(ctx: JobContext) -> Validated:
            result = compute(ctx)
            models = _as_models(model_of(result), ctx.outputs)
            validation = None
            if ctx.validation is not None and models:
                ctx.progress(0.75, "validating")
                validation = _validate_models(models, ctx)
            return Validated(result, models, validation, ctx.validation.source if ctx.validation else None)

        def document_validated(r: Validated) -> dict[str, Any]:
            doc = document(r.result)
            if r.validation is not None:
                names = list(r.validation)
                vd = {n: v.to_dict() for n, v in r.validation.items()}
                doc["validation"] = ({**vd[names[0]], "source": r.source} if len(names) == 1
                                     else {"outputs": vd, "source": r.source})
            return doc

        def curves_validated(r: Validated, ctx: JobContext) -> list[Curve]:
            out = list(curves(r.result, ctx))
            if r.validation is not None:
                names = list(r.validation)
                for i, v in enumerate(r.validation.values()):
                    for c in v.curves().values():
                        out.append(Curve(c["name"] + _suffix(names, i), c["x_label"], np.asarray(c["x"]),
                                         {k: np.asarray(x) for k, x in c["series"].items()}, c["units"],
                                         f"{c['name']} on the validation data ({names[i]})"))
            return out

        def artifacts_validated(r: Validated, ctx: JobContext) -> dict[str, bytes]:
            out = dict(artifacts(r.result, ctx))
            if r.models:
                out["model.json"] = json.dumps(model_document(r.models, ctx), allow_nan=False).encode()
            return out

        object.__setattr__(self, "compute", compute_validated)
        object.__setattr__(self, "document", document_validated)
        object.__setattr__(self, "curves", curves_validated)
        object.__setattr__(self, "artifacts", artifacts_validated)
