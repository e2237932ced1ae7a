"""Reading a server-sent event stream (``text/event-stream``) with httpx."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httpx


class StreamUnavailable(Exception):  # noqa: N818 - a signal to fall back to polling
    """The service offers no event stream at this path (404, 405, 501, or not an event stream)."""


@dataclass(frozen=True)
class Event:
    """One server-sent event: ``event`` type (``message`` by default), ``data``, ``id``."""

    event: str
    data: str
    id: str | None

    def json(self) -> Any:
        return json.loads(self.data)


def parse_lines(lines: Iterator[str]) -> Iterator[Event]:
    """The events of a stream's lines (comments and ``retry:`` fields skipped)."""
    event, data, last_id = "message", [], None
    for line in lines:
        if line == "":
            if data:
                yield Event(event, "\n".join(data), last_id)
            event, data = "message", []
            continue
        if line.startswith(":"):
            continue
        key, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if key == "event":
            event = value
        elif key == "data":
            data.append(value)
        elif key == "id":
            last_id = value


def iter_events(
    http: httpx.Client,
    path: str,
    *,
    deadline: float | None = None,
    last_event_id: str | None = None,
    params: dict[str, Any] | None = None,
) -> Iterator[Event]:
    """Follow the event stream at ``path`` until the service ends it or ``deadline`` passes.

    Raises ``StreamUnavailable`` if the path is no event stream, ``httpx.HTTPError`` if it breaks off.
    """
    headers = {"Accept": "text/event-stream", **({"Last-Event-ID": last_event_id} if last_event_id else {})}
    read = 60.0 if deadline is None else max(min(deadline - time.monotonic(), 60.0), 0.5)
    timeout = httpx.Timeout(connect=10.0, read=read, write=10.0, pool=10.0)  # the service pings every 15 s
    with http.stream("GET", path, headers=headers, params=params, timeout=timeout) as response:
        ctype = response.headers.get("content-type", "")
        if response.status_code != 200 or not ctype.startswith("text/event-stream"):
            raise StreamUnavailable(response.status_code)
        for event in parse_lines(response.iter_lines()):
            yield event
            if deadline is not None and time.monotonic() > deadline:
                return
