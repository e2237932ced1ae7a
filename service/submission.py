"""Job submission: a spec checked against its kind and record, stored as a job document and queued.

``submit`` (one job, optionally idempotent) and ``submit_batch`` (all or nothing) raise ``ProblemError``
for what the client must change (422, 400, 413) and for an unreachable broker (503, nothing stored).
"""

from __future__ import annotations

import contextlib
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
    return _checked_spec(storage, settings, spec, loc)[0]


# fewest samples a validation part may have
MIN_VALIDATION_SAMPLES = 10


def _validation_plan(
    storage: Storage, spec: JobSpec, summary: dict[str, Any], loc: list[Any]
) -> dict[str, Any] | None:
    """Where the job's validation data comes from (stored in the job document as ``validation``).

    ``{"record_id", "split_index", "horizon", "n_samples"}``: another record (``split_index`` None), or the
    samples from ``split_index`` on of the job's record (estimation on the ones before).
    """
    v = spec.validation
    if spec.validation_record_id is None and v is None:
        return None
    horizon = v.horizon if v is not None else 1
    n = summary["n_samples"]
    if spec.validation_record_id is not None:
        if v is not None and (v.fraction is not None or v.start_time is not None):
            raise _invalid(
                "give either validation_record_id or a split (validation.fraction / start_time), not both",
                [{"loc": [*loc, "validation"], "msg": "a split and a validation record exclude each other",
                  "type": "validation_conflict"}],
            )
        try:
            other = storage.record_summary(spec.validation_record_id)
        except NotFound:
            raise _invalid(
                f"there is no record {spec.validation_record_id[:100]!r}",
                [{"loc": [*loc, "validation_record_id"], "msg": "record not found", "type": "not_found"}],
            ) from None
        names = {c["name"] for c in other["channels"]}
        missing = [c for c in [*spec.inputs, *spec.outputs, *spec.references] if c not in names]
        problems = []
        if missing:
            problems.append(f"validation record {spec.validation_record_id} lacks channel(s) {missing}")
        if not math.isclose(other["dt"], summary["dt"], rel_tol=1e-9):
            problems.append(f"validation record {spec.validation_record_id} has dt={other['dt']}, the "
                            f"estimation record dt={summary['dt']}")
        if other["n_samples"] < MIN_VALIDATION_SAMPLES:
            problems.append(f"validation record {spec.validation_record_id} has {other['n_samples']} "
                            f"samples; at least {MIN_VALIDATION_SAMPLES} are needed")
        if problems:
            raise _invalid("; ".join(problems), [{"loc": [*loc, "validation_record_id"], "msg": p,
                                                  "type": "validation_record"} for p in problems])
        return {"record_id": spec.validation_record_id, "split_index": None, "horizon": horizon,
                "n_samples": other["n_samples"]}
    if (v.fraction is None) == (v.start_time is None):
        raise _invalid(
            "validation needs exactly one of fraction and start_time (or a validation_record_id)",
            [{"loc": [*loc, "validation"], "msg": "give fraction or start_time", "type": "validation_split"}],
        )
    if v.fraction is not None:
        split = int(round(n * (1.0 - v.fraction)))
        where = f"fraction {v.fraction}"
    else:
        split = int(math.ceil((v.start_time - summary["t0"]) / summary["dt"] - 1e-9))
        where = f"start_time {v.start_time} s"
    if n - split < MIN_VALIDATION_SAMPLES or split < 1:
        raise _invalid(
            f"validation {where} splits record {spec.record_id} ({n} samples from t0={summary['t0']} s) at "
            f"sample {split}: the estimation part needs at least 1 sample and the validation part at least "
            f"{MIN_VALIDATION_SAMPLES}",
            [{"loc": [*loc, "validation"], "msg": "the split leaves too few samples",
              "type": "validation_split"}],
        )
    return {"record_id": spec.record_id, "split_index": split, "horizon": horizon, "n_samples": n - split}


def _checked_spec(
    storage: Storage, settings: Settings, spec: JobSpec, loc: list[Any]
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """``validate_spec``'s work: the effective params and the validation plan (:func:`_validation_plan`)."""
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
    plan = _validation_plan(storage, spec, summary, loc)
    if plan is not None and kind.model_of is None:  # it would be ignored: say so rather than drop it
        raise _invalid(
            f"kind {spec.kind!r} takes no validation part (validation / validation_record_id); "
            "its params say how it validates, if it does",
            [{"loc": [*loc, "validation" if spec.validation is not None else "validation_record_id"],
              "msg": "not taken by this kind", "type": "validation_not_supported"}],
        )
    info = RecordInfo(
        id=spec.record_id,
        # the kind checks what it will be fitted on: the estimation part of a split record
        n_samples=summary["n_samples"] if plan is None or plan["split_index"] is None
        else plan["split_index"],
        dt=summary["dt"],
        channels=tuple(names),
        summary=summary,
        validation=plan,
    )
    try:
        kind.check(info, spec.inputs, spec.outputs, spec.references, params)
    except SubmissionError as exc:
        errs = [{**e, "loc": [*loc, *e.get("loc", [])]} for e in exc.errors]
        raise _invalid(exc.detail, errs or [{"loc": loc, "msg": exc.detail, "type": "value_error"}]) from None
    return params.model_dump(mode="json"), plan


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
    body = spec.model_dump(mode="json")
    # unset: the same fingerprint as before they existed
    for key in ("validation_record_id", "validation", "callback_url"):
        if body.get(key) is None:
            body.pop(key, None)
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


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


def _idempotent_id(idempotency_key: str, tenant: str | None = None) -> str:
    """The job id an ``Idempotency-Key`` maps to (the same key of the same tenant always names the same
    job; keys are per tenant)."""
    key = idempotency_key.strip().strip('"')
    if not key or not key.isprintable():
        raise ProblemError(
            400,
            "Bad request",
            "Idempotency-Key must be a non-empty printable string",
            type_=TYPE_BASE + "bad-idempotency-key",
        )
    scope = "" if tenant is None else f"tenant:{tenant}:"
    return "job_" + hashlib.sha256(("idem:" + scope + key).encode()).hexdigest()[:20]


def _job_doc(
    job_id: str, spec: JobSpec, params: dict[str, Any], plan: dict[str, Any] | None = None
) -> dict[str, Any]:
    fingerprint = _fingerprint(spec)
    doc = new_job_doc(
        job_id, spec.kind, spec.record_id, spec.inputs, spec.outputs, spec.references, params, fingerprint
    )
    if plan is not None:
        doc["validation"] = plan
    if spec.callback_url is not None:  # worker/webhooks.py posts the finished job there
        doc["callback_url"] = spec.callback_url
    return doc


def _queue_or_withdraw(storage: Storage, settings: Settings, docs: list[dict[str, Any]]) -> None:
    """Queue the first attempt of every job (created with ``durable=False``), then list the documents and
    make them durable; if the broker fails, delete them all (503), and if the fsync fails, delete them
    and raise.

    The attempts go to the broker (one transaction) before the index rows and the fsync, and its reply is
    read after the fsync: a worker picks a job up meanwhile, and the broker's round trip overlaps them
    instead of preceding them. The submission is answered (``202``) only once both are done, and an
    attempt whose document is gone does nothing.
    """
    try:
        sent = q.send_first_attempts([doc["id"] for doc in docs], settings)
    except redis.RedisError as exc:
        _withdraw(storage, docs)
        raise _broker_down(exc) from None
    refused: redis.RedisError | None = None
    try:
        try:
            for doc in docs:
                storage.make_job_durable(doc)
        finally:  # the reply is read whatever happened (it frees the broker connection)
            try:
                q.confirm_sent(sent)
            except redis.RedisError as exc:
                refused = exc
    except OSError:
        _withdraw(storage, docs)
        raise
    if refused is not None:
        _withdraw(storage, docs)
        raise _broker_down(refused) from None


def _withdraw(storage: Storage, docs: list[dict[str, Any]]) -> None:
    """Delete the jobs of a submission that failed (attempts already queued find no document)."""
    for doc in docs:
        with contextlib.suppress(NotFound):
            storage.delete_job(doc["id"])


def submit(
    storage: Storage, settings: Settings, spec: JobSpec, idempotency_key: str | None = None
) -> dict[str, Any]:
    """Validate, store and queue one job (on the broker and queue of ``settings``); returns its document.

    With an ``idempotency_key`` already used for the same spec, the first job's document is returned
    and nothing new is queued; used for a different spec, ``422``.
    """
    params, plan = _checked_spec(storage, settings, spec, ["body"])
    tenant = getattr(storage, "tenant", None)  # a TenantStorage's (service/tenants.py)
    job_id = _new_id() if idempotency_key is None else _idempotent_id(idempotency_key, tenant)
    doc = _job_doc(job_id, spec, params, plan)
    if not storage.create_job(doc, durable=False):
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
    checked = [_checked_spec(storage, settings, spec, ["body", "jobs", i]) for i, spec in enumerate(specs)]
    docs = [_job_doc(_new_id(), spec, params, plan)
            for spec, (params, plan) in zip(specs, checked, strict=True)]
    for doc in docs:
        storage.create_job(doc, durable=False)
    _queue_or_withdraw(storage, settings, docs)
    return docs
