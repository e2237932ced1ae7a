"""A synchronous client of the sysid service (``httpx`` only; ``numpy`` for curves as arrays).

``Client()`` reads the service address from ``SYSID_URL`` (default ``http://127.0.0.1:8000``) and the API
key from ``SYSID_API_KEY``. Every failure is an ``ApiError``. Requests that are safe to repeat (reads,
deletes, job submissions, which always carry an ``Idempotency-Key``) are retried with exponential backoff
on connection errors, 429 and 502/503/504, honouring ``Retry-After``.
"""

from __future__ import annotations

import json
import os
import random
import time
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from sysid_client.errors import ApiError
from sysid_client.events import StreamUnavailable, iter_events

DEFAULT_URL = "http://127.0.0.1:8000"
TERMINAL = frozenset({"succeeded", "failed", "canceled"})
RETRY_STATUSES = frozenset({429, 502, 503, 504})
CONTENT_TYPES = {
    ".csv": "text/csv",
    ".json": "application/json",
    ".mcap": "application/x-mcap",
    ".txt": "text/plain",  # whitespace-separated tables (DaISy .dat files), optionally headerless
    ".dat": "text/plain",
}

ProgressCallback = Callable[[dict[str, Any]], None]


@dataclass(frozen=True)
class CurveArrays:
    """A job's curve as numpy arrays: ``x`` and the named ``series`` (NaN where the service sent null)."""

    name: str
    x_label: str
    x: Any
    series: dict[str, Any]
    units: dict[str, str] = field(default_factory=dict)
    n_points_total: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "x_label": self.x_label,
            "x": self.x.tolist(),
            "series": {k: v.tolist() for k, v in self.series.items()},
            "units": dict(self.units),
            "n_points_total": self.n_points_total,
        }


def _numpy() -> Any:
    try:
        import numpy
    except ImportError:  # pragma: no cover - the client installs without numpy
        raise ImportError("curves as arrays need numpy: pip install numpy (or use curve_data())") from None
    return numpy


class Client:
    """The sysid service over HTTP.

    Parameters
    ----------
    base_url : str, optional
        The service's address; default ``$SYSID_URL`` or ``http://127.0.0.1:8000``.
    api_key : str, optional
        Sent as ``Authorization: Bearer``; default ``$SYSID_API_KEY`` (none: no header).
    timeout : float
        Seconds per request.
    retries : int
        Further tries of a request that is safe to repeat (0: no retry).
    backoff : float
        First retry delay in seconds; doubled each time (with jitter), capped at 30 s.
    transport : httpx.BaseTransport, optional
        For tests (e.g. ``httpx.MockTransport``).
    """

    def __init__(
        self,
        base_url: str | None = None,
        api_key: str | None = None,
        *,
        timeout: float = 30.0,
        retries: int = 5,
        backoff: float = 0.5,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.base_url = (base_url or os.environ.get("SYSID_URL") or DEFAULT_URL).rstrip("/")
        key = api_key if api_key is not None else os.environ.get("SYSID_API_KEY")
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        self.retries = retries
        self.backoff = backoff
        self._http = httpx.Client(
            base_url=self.base_url, timeout=timeout, headers=headers, transport=transport
        )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- transport ---------------------------------------------------------------------------------

    def _delay(self, attempt: int, response: httpx.Response | None) -> float:
        if response is not None:
            with_header = response.headers.get("retry-after", "")
            if with_header.replace(".", "", 1).isdigit():
                return min(float(with_header), 30.0)
        return min(self.backoff * 2**attempt, 30.0) * (0.5 + random.random() / 2)

    def request(self, method: str, path: str, *, retry: bool | None = None, **kwargs: Any) -> httpx.Response:
        """Send a request; a non-2xx answer raises ``ApiError``.

        ``retry`` (default: every method but ``POST``) says whether the request may be repeated after a
        connection error, 429 or 502/503/504; a ``POST`` is always retried when it could not connect.
        """
        if retry is None:
            retry = method.upper() != "POST"
        attempt = 0
        while True:
            response = None
            try:
                response = self._http.request(method, path, **kwargs)
            except httpx.TransportError as exc:
                can = retry or isinstance(exc, httpx.ConnectError)
                if not can or attempt >= self.retries:
                    raise ApiError(
                        None, "Service unreachable", f"{method} {self.base_url}{path}: {exc}"
                    ) from exc
            else:
                if response.status_code < 400:
                    return response
                if not retry or response.status_code not in RETRY_STATUSES or attempt >= self.retries:
                    raise _error(response)
            time.sleep(self._delay(attempt, response))
            attempt += 1

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self.request(method, path, **kwargs).json()

    # -- records -----------------------------------------------------------------------------------

    def upload(
        self,
        source: str | os.PathLike[str] | Mapping[str, Any] | Any,
        *,
        name: str | None = None,
        dt: float | None = None,
        t0: float | None = None,
        time_column: str | None = None,
        resample: str | None = None,
        units: Mapping[str, str] | None = None,
        **options: str | Sequence[str],
    ) -> dict[str, Any]:
        """Upload a record and return its summary.

        Parameters
        ----------
        source : path, mapping or DataFrame-like
            A ``.csv``, ``.json`` or ``.mcap`` file (the name defaults to the file's stem); a mapping of
            channel name to a 1-D sequence (needs ``dt``); or a DataFrame-like object (``.columns`` and
            ``df[column]``), whose ``time_column`` (if given) holds the time stamps.
        name, dt, t0, time_column, resample
            As the service's ``POST /v1/records`` (``resample="linear"`` for non-uniform time stamps).
        units : mapping, optional
            Unit of each channel (mapping and DataFrame sources).
        **options
            Further query parameters of a file upload (``names``, ``columns``, ``topics``, ``fields``,
            ``time_source``); a sequence is sent comma-separated.

        Returns
        -------
        dict
            The record summary (``id``, ``n_samples``, ``dt``, ``channels``, ...).
        """
        params = {k: v for k, v in {"resample": resample}.items() if v is not None}
        if isinstance(source, (str, os.PathLike)):
            path = Path(source)
            ctype = CONTENT_TYPES.get(path.suffix.lower())
            if ctype is None:
                raise ApiError(
                    None, "Unsupported file", f"{path.name}: expected one of {sorted(CONTENT_TYPES)}"
                )
            params.update({k: v for k, v in {"dt": dt, "t0": t0, "time_column": time_column}.items() if v})
            params.update({k: v if isinstance(v, str) else ",".join(v) for k, v in options.items() if v})
            params["name"] = name or path.stem
            return self._json(
                "POST",
                "/v1/records",
                params=params,
                content=path.read_bytes(),
                headers={"content-type": ctype},
            )
        body = _record_body(source, name=name, dt=dt, t0=t0, time_column=time_column, units=units)
        return self._json("POST", "/v1/records", params=params, json=body)

    def record(self, record_id: str) -> dict[str, Any]:
        return self._json("GET", f"/v1/records/{record_id}")

    def records(self) -> Iterator[dict[str, Any]]:
        """Every record, newest first (follows the pages)."""
        return self._pages("/v1/records", {})

    def delete_record(self, record_id: str) -> None:
        self.request("DELETE", f"/v1/records/{record_id}")

    # -- jobs --------------------------------------------------------------------------------------

    def submit(
        self,
        kind: str,
        record_id: str,
        inputs: Sequence[str] = (),
        outputs: Sequence[str] = (),
        references: Sequence[str] = (),
        params: Mapping[str, Any] | None = None,
        *,
        idempotency_key: str | None = None,
        callback_url: str | None = None,
        wait: float | None = None,
    ) -> dict[str, Any]:
        """Submit one job; returns the job (``status`` ``queued``, or with ``wait``, the job once it is
        terminal or as it is after ``wait`` seconds, at most 60: submit and wait in one request).

        Every submission carries an ``Idempotency-Key`` (a random one unless given), so a retry after a
        lost answer returns the job the first try created instead of a second job.
        """
        spec = _spec(kind, record_id, inputs, outputs, references, params, callback_url)
        key = idempotency_key or f"client-{uuid.uuid4().hex}"
        waiting: dict[str, Any] = {}
        if wait is not None:  # the answer may take ``wait`` seconds longer than any other
            waiting = {"params": {"wait": wait}, "timeout": (self._http.timeout.read or 30.0) + wait}
        headers = {"Idempotency-Key": key}
        return self._json("POST", "/v1/jobs", json=spec, headers=headers, retry=True, **waiting)

    def submit_batch(
        self, specs: Sequence[Mapping[str, Any]], *, callback_url: str | None = None
    ) -> list[dict[str, Any]]:
        """Submit several job specs (dicts with ``kind``, ``record_id``, ``inputs``, ...) all or nothing;
        ``callback_url``: the webhook of every job without one of its own."""
        body: dict[str, Any] = {"jobs": [dict(s) for s in specs]}
        if callback_url is not None:
            body["callback_url"] = callback_url
        # retried only where nothing was stored: no connection, or 503 (the broker refused, all undone)
        attempt = 0
        while True:
            try:
                return self._json("POST", "/v1/jobs/batch", json=body, retry=False)["jobs"]
            except ApiError as exc:
                if exc.status != 503 or attempt >= self.retries:
                    raise
            time.sleep(self._delay(attempt, None))
            attempt += 1

    def job(self, job_id: str) -> dict[str, Any]:
        return self._json("GET", f"/v1/jobs/{job_id}")

    def jobs(
        self, *, status: str | None = None, kind: str | None = None, record_id: str | None = None
    ) -> Iterator[dict[str, Any]]:
        """Jobs, newest first, optionally filtered (follows the pages)."""
        filters = {"status": status, "kind": kind, "record_id": record_id}
        return self._pages("/v1/jobs", {k: v for k, v in filters.items() if v is not None})

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self._json("POST", f"/v1/jobs/{job_id}/cancel", retry=True)

    def delete_job(self, job_id: str) -> None:
        self.request("DELETE", f"/v1/jobs/{job_id}")

    def wait(
        self,
        job_id: str,
        *,
        timeout: float | None = None,
        progress: ProgressCallback | None = None,
        poll: float = 0.5,
    ) -> dict[str, Any]:
        """Wait until the job is terminal and return it; ``progress(job)`` is called on every change.

        Listens to the job's server-sent events (``GET /v1/jobs/{id}/events``) and falls back to polling
        ``GET /v1/jobs/{id}`` every ``poll`` seconds where the stream is not available or breaks off. A
        job that is still not finished after ``timeout`` seconds raises ``TimeoutError``.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        seen: dict[str, Any] = {}

        def changed(job: dict[str, Any]) -> bool:
            key = (job.get("status"), json.dumps(job.get("progress"), sort_keys=True), job.get("attempt"))
            if progress is not None and key != seen.get("key"):
                progress(job)
            seen["key"] = key
            return job.get("status") in TERMINAL

        job = self._wait_events(job_id, deadline, changed)
        while job is None or job.get("status") not in TERMINAL:
            job = self.job(job_id)
            if changed(job):
                break
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} still {job['status']} after {timeout:g} s")
            time.sleep(poll)
        return job

    def _wait_events(
        self, job_id: str, deadline: float | None, changed: Callable[[dict[str, Any]], bool]
    ) -> dict[str, Any] | None:
        """Follow the job's event stream until it ends; the last job seen (None if no stream)."""
        last: dict[str, Any] | None = None
        try:
            for event in iter_events(self._http, f"/v1/jobs/{job_id}/events", deadline=deadline):
                job = event.json()
                if not isinstance(job, dict) or "status" not in job:
                    continue
                last = job
                if changed(job):
                    return job
        except (StreamUnavailable, httpx.HTTPError, ValueError):
            pass  # no stream, or a broken one: poll from here on
        return last

    # -- results -----------------------------------------------------------------------------------

    def result(self, job_id: str) -> dict[str, Any]:
        """The result document of a succeeded job (``409`` ``ApiError`` before)."""
        return self._json("GET", f"/v1/jobs/{job_id}/result")

    def curves(self, job_id: str) -> list[dict[str, Any]]:
        """The job's curves (name, x_label, series, n_points), without samples."""
        return self._json("GET", f"/v1/jobs/{job_id}/curves")["curves"]

    def curve_data(self, job_id: str, name: str, *, max_points: int | None = None) -> dict[str, Any]:
        """One curve as the service's JSON (lists, ``None`` for missing values)."""
        params = {"max_points": max_points} if max_points else {}
        return self._json("GET", f"/v1/jobs/{job_id}/curves/{name}", params=params)

    def curve_csv(self, job_id: str, name: str, *, max_points: int | None = None) -> str:
        params: dict[str, Any] = {"format": "csv", **({"max_points": max_points} if max_points else {})}
        return self.request("GET", f"/v1/jobs/{job_id}/curves/{name}", params=params).text

    def curve(self, job_id: str, name: str, *, max_points: int | None = None) -> CurveArrays:
        """One curve as numpy arrays (float64, NaN for missing values)."""
        np = _numpy()
        doc = self.curve_data(job_id, name, max_points=max_points)

        def arr(v: list[float | None]) -> Any:
            return np.array([np.nan if x is None else x for x in v], dtype=np.float64)

        return CurveArrays(
            name=doc["name"],
            x_label=doc["x_label"],
            x=arr(doc["x"]),
            series={k: arr(v) for k, v in doc["series"].items()},
            units=doc.get("units") or {},
            n_points_total=int(doc.get("n_points_total", len(doc["x"]))),
        )

    def model(self, job_id: str) -> dict[str, Any]:
        """The identified model of a succeeded job (``GET /v1/jobs/{id}/model``)."""
        return self._json("GET", f"/v1/jobs/{job_id}/model")

    def artifacts(self, job_id: str) -> list[dict[str, Any]]:
        return self._json("GET", f"/v1/jobs/{job_id}/artifacts")["artifacts"]

    def artifact(self, job_id: str, name: str, path: str | os.PathLike[str] | None = None) -> bytes:
        """An artifact's bytes (also written to ``path`` if given)."""
        data = self.request("GET", f"/v1/jobs/{job_id}/artifacts/{name}").content
        if path is not None:
            Path(path).write_bytes(data)
        return data

    def export(self, job_id: str, path: str | os.PathLike[str], *, format: str = "mcap") -> int:  # noqa: A002
        """Write the job's export (``GET /v1/jobs/{id}/export``) to ``path``; returns the bytes written."""
        data = self.request("GET", f"/v1/jobs/{job_id}/export", params={"format": format}).content
        Path(path).write_bytes(data)
        return len(data)

    def kinds(self) -> list[dict[str, Any]]:
        return self._json("GET", "/v1/kinds")

    # -- webhooks ----------------------------------------------------------------------------------

    def webhook_secret(self, *, rotate: bool = False) -> dict[str, Any]:
        """This tenant's webhook secret: ``{tenant, secret, created_at, source}``.

        ``rotate=True`` replaces it first (``POST /v1/webhooks/secret/rotate``): deliveries from then on
        are signed with the new one.
        """
        if rotate:
            return self._json("POST", "/v1/webhooks/secret/rotate", retry=True)
        return self._json("GET", "/v1/webhooks/secret")

    # -- helpers -----------------------------------------------------------------------------------

    def _pages(self, path: str, params: dict[str, Any]) -> Iterator[dict[str, Any]]:
        token = None
        while True:
            page = self._json(
                "GET", path, params={**params, "page_size": 200, **({"page_token": token} if token else {})}
            )
            yield from page["items"]
            token = page.get("next_page_token")
            if not token:
                return


def _error(response: httpx.Response) -> ApiError:
    try:
        body: Any = response.json()
    except ValueError:
        body = response.text
    return ApiError.from_response(response.status_code, body, response.reason_phrase)


def _spec(
    kind: str,
    record_id: str,
    inputs: Sequence[str],
    outputs: Sequence[str],
    references: Sequence[str],
    params: Mapping[str, Any] | None,
    callback_url: str | None = None,
) -> dict[str, Any]:
    spec: dict[str, Any] = {
        "kind": kind,
        "record_id": record_id,
        "inputs": list(inputs),
        "outputs": list(outputs),
        "references": list(references),
        "params": dict(params or {}),
    }
    if callback_url:
        spec["callback_url"] = callback_url
    return spec


def _as_list(values: Any) -> list[Any]:
    values = values.tolist() if hasattr(values, "tolist") else list(values)
    return [float(v) for v in values]


def _record_body(
    source: Any,
    *,
    name: str | None,
    dt: float | None,
    t0: float | None,
    time_column: str | None,
    units: Mapping[str, str] | None,
) -> dict[str, Any]:
    """The JSON body of a record from a mapping of channels or a DataFrame-like object."""
    columns = list(source.columns) if hasattr(source, "columns") else list(source)
    channels = {str(c): _as_list(source[c]) for c in columns if c != time_column}
    body: dict[str, Any] = {"channels": channels}
    if name:
        body["name"] = name
    if units:
        body["units"] = dict(units)
    if time_column is not None:
        body["time"] = _as_list(source[time_column])
    elif dt is not None:
        body["dt"] = dt
        if t0 is not None:
            body["t0"] = t0
    else:
        raise ApiError(None, "Missing time base", "give dt (or time_column) for a record of arrays")
    return body
