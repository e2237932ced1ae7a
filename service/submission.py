"""Job submission: a spec checked against its kind and record, stored as a job document and queued.

``submit`` (one job, optionally idempotent) and ``submit_batch`` (all or nothing) raise ``ProblemError``
for what the client must change (422, 400, 413) and for an unreachable broker (503, nothing stored).
"""

from __future__ import annotations

import hashlib
import json
import math
import uuid
from typing import Any

import redis
from pydantic import ValidationError

from service import queue as q
from service.jobs import new_job_doc
from service.kinds import RecordInfo, SubmissionError, get_kind, registry
from service.problems import TYPE_BASE, ProblemError, clean_errors
from service.schemas import JobSpec
from service.settings import Settings
from service.storage import NotFound, Storage


def _invalid(detail: str, errors: list[dict[str, Any]]) -> ProblemError:
    return ProblemError(422, "Invalid job", detail, type_=TYPE_BASE + "invalid-job", errors=errors)


def validate_spec(storage: Storage, settings: Settings, spec: JobSpec, loc: list[Any]) -> dict[str, Any]:
    """Check a job spec against the kind (as ``settings`` enable and limit it) and the record.

    Returns the effective params; raises ``ProblemError(422)`` with field-level ``errors`` under ``loc``.
    """
    kind = get_kind(spec.kind, settings)
    if kind is None:
        known = sorted(registry(settings))
        raise _invalid(
            f"unknown job kind {spec.kind[:100]!r}; known kinds: {known}",
            [{"loc": [*loc, "kind"], "msg": f"unknown kind; expected one of {known}", "type": "enum"}],
        )
    try:
        summary = storage.record_summary(spec.record_id)
    except NotFound:
        raise _invalid(
            f"there is no record {spec.record_id[:100]!r}",
            [{"loc": [*loc, "record_id"], "msg": "record not found", "type": "not_found"}],
        ) from None
    names = [c["name"] for c in summary["channels"]]
    errors = []
    for role, (lo, hi) in (
        ("inputs", kind.inputs),
        ("outputs", kind.outputs),
        ("references", kind.references),
    ):
        chosen = getattr(spec, role)
        if len(chosen) < lo or (hi is not None and len(chosen) > hi):
            want = f"exactly {lo}" if lo == hi else (f"at least {lo}" if hi is None else f"{lo} to {hi}")
            errors.append(
                {
                    "loc": [*loc, role],
                    "msg": f"{spec.kind} takes {want} {role} channel(s), got {len(chosen)}",
                    "type": "channel_count",
                }
            )
        unknown = [(i, c) for i, c in enumerate(chosen) if c not in names]
        for i, c in unknown[:10]:  # a few say what is wrong; thousands would only bloat the answer
            errors.append(
                {
                    "loc": [*loc, role, i],
                    "msg": f"channel {str(c)[:100]!r} is not in record {spec.record_id} (channels: {names})",
                    "type": "unknown_channel",
                }
            )
        if len(unknown) > 10:
            errors.append(
                {
                    "loc": [*loc, role],
                    "msg": f"and {len(unknown) - 10} more unknown",
                    "type": "unknown_channel",
                },
            )
        if len(set(chosen)) != len(chosen):
            errors.append({"loc": [*loc, role], "msg": "a channel is listed twice", "type": "duplicate"})
    for role in ("inputs", "references"):
        both = sorted(set(spec.outputs) & set(getattr(spec, role)))
        if both:
            errors.append(
                {
                    "loc": [*loc, role],
                    "msg": f"channel(s) {both} are listed as outputs and as {role}; a channel cannot be "
                    "both what the model explains and what it is driven by",
                    "type": "overlapping_channels",
                }
            )
    errors.extend(_unjsonable(spec.params, [*loc, "params"]))
    if errors:
        raise _invalid("; ".join(e["msg"] for e in errors), errors)
    try:
        params = kind.params_model.model_validate(spec.params, context={"settings": settings})
    except ValidationError as exc:
        errs = clean_errors(exc.errors())
        for e in errs:
            e["loc"] = [*loc, "params", *e["loc"]]
        raise _invalid(
            "invalid params: "
            + "; ".join(f"{'.'.join(map(str, e['loc'][len(loc) + 1 :]))}: {e['msg']}" for e in errs),
            errs,
        ) from None
    info = RecordInfo(
        id=spec.record_id,
        n_samples=summary["n_samples"],
        dt=summary["dt"],
        channels=tuple(names),
        summary=summary,
    )
    try:
        kind.check(info, spec.inputs, spec.outputs, spec.references, params)
    except SubmissionError as exc:
        errs = [{**e, "loc": [*loc, *e.get("loc", [])]} for e in exc.errors]
        raise _invalid(exc.detail, errs or [{"loc": loc, "msg": exc.detail, "type": "value_error"}]) from None
    return params.model_dump(mode="json")


def _unjsonable(value: Any, loc: list[Any], depth: int = 0) -> list[dict[str, Any]]:
    """Errors for values in ``params`` that JSON cannot carry back: NaN/Infinity, invalid Unicode."""
    if isinstance(value, float) and not math.isfinite(value):
        return [
            {
                "loc": loc,
                "msg": f"{value} is not a number this service accepts (NaN, Infinity and numbers beyond "
                "the float64 range are refused)",
                "type": "finite_number",
            }
        ]
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            return [{"loc": loc, "msg": "not valid Unicode (lone surrogate)", "type": "string_unicode"}]
        return []
    if depth > 20 and isinstance(value, (dict, list)):
        return [{"loc": loc, "msg": "nested too deeply", "type": "too_deep"}]
    out: list[dict[str, Any]] = []
    if isinstance(value, dict):
        for k, v in value.items():
            key = k.encode("utf-8", "backslashreplace").decode("utf-8")
            if key != k:
                out.append({"loc": [*loc, key], "msg": "key is not valid Unicode", "type": "string_unicode"})
            out.extend(_unjsonable(v, [*loc, key], depth + 1))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out.extend(_unjsonable(v, [*loc, i], depth + 1))
    return out


def _fingerprint(spec: JobSpec) -> str:
    return hashlib.sha256(json.dumps(spec.model_dump(mode="json"), sort_keys=True).encode()).hexdigest()


def _new_id() -> str:
    return "job_" + uuid.uuid4().hex[:20]


def _broker_down(exc: Exception) -> ProblemError:
    return ProblemError(
        503,
        "Service unavailable",
        f"the job queue is unreachable ({type(exc).__name__}); nothing was stored, retry later",
        type_=TYPE_BASE + "broker-unavailable",
        headers={"Retry-After": "5"},
    )


def _idempotent_id(idempotency_key: str) -> str:
    """The job id an ``Idempotency-Key`` maps to (the same key always names the same job)."""
    key = idempotency_key.strip().strip('"')
    if not key or not key.isprintable():
        raise ProblemError(
            400,
            "Bad request",
            "Idempotency-Key must be a non-empty printable string",
            type_=TYPE_BASE + "bad-idempotency-key",
        )
    return "job_" + hashlib.sha256(("idem:" + key).encode()).hexdigest()[:20]


def _job_doc(job_id: str, spec: JobSpec, params: dict[str, Any]) -> dict[str, Any]:
    fingerprint = _fingerprint(spec)
    return new_job_doc(
        job_id, spec.kind, spec.record_id, spec.inputs, spec.outputs, spec.references, params, fingerprint
    )


def _queue_or_withdraw(storage: Storage, settings: Settings, docs: list[dict[str, Any]]) -> None:
    """Queue the first attempt of every job; if the broker fails, delete them all (503)."""
    try:
        for doc in docs:
            q.enqueue(doc["id"], 1, settings)
    except redis.RedisError as exc:
        for doc in docs:  # attempts already queued find no document and do nothing
            storage.delete_job(doc["id"])
        raise _broker_down(exc) from None


def submit(
    storage: Storage, settings: Settings, spec: JobSpec, idempotency_key: str | None = None
) -> dict[str, Any]:
    """Validate, store and queue one job (on the broker and queue of ``settings``); returns its document.

    With an ``idempotency_key`` already used for the same spec, the first job's document is returned
    and nothing new is queued; used for a different spec, ``422``.
    """
    params = validate_spec(storage, settings, spec, ["body"])
    job_id = _new_id() if idempotency_key is None else _idempotent_id(idempotency_key)
    doc = _job_doc(job_id, spec, params)
    if not storage.create_job(doc):
        first = storage.load_job(job_id)
        if first.get("fingerprint") != doc["fingerprint"]:
            raise ProblemError(
                422,
                "Idempotency-Key reused",
                "this Idempotency-Key was already used for a "
                f"different request (job {job_id}); use a new key for a new job",
                type_=TYPE_BASE + "idempotency-key-reused",
                job_id=job_id,
            )
        return first
    _queue_or_withdraw(storage, settings, [doc])
    return doc


def submit_batch(storage: Storage, settings: Settings, specs: list[JobSpec]) -> list[dict[str, Any]]:
    """All or nothing: every spec is validated first; if one is refused, none is stored or queued."""
    limit = settings.max_batch
    if len(specs) > limit:
        raise ProblemError(
            413,
            "Batch too large",
            f"{len(specs)} jobs in one batch; the limit is {limit} (SYSID_MAX_BATCH)",
            type_=TYPE_BASE + "batch-too-large",
        )
    all_params = [validate_spec(storage, settings, spec, ["body", "jobs", i]) for i, spec in enumerate(specs)]
    docs = [_job_doc(_new_id(), spec, params) for spec, params in zip(specs, all_params, strict=True)]
    for doc in docs:
        storage.create_job(doc)
    _queue_or_withdraw(storage, settings, docs)
    return docs
