"""Cursor pagination (newest first): ``page_size`` + an opaque ``page_token`` bound to the filters.

The token is the (created_ts, id) key of the last item of the previous page and a hash of the filters;
pages are cut by the listing index (service/index.py), so a page costs O(page_size).
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
from typing import Any

from service.problems import TYPE_BASE, ProblemError


def _filters_hash(filters: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(filters, sort_keys=True).encode()).hexdigest()[:12]


def decode_token(page_token: str | None, filters: dict[str, Any]) -> tuple[float, str] | None:
    """The (created_ts, id) key a ``page_token`` continues after; ``400`` if it is not one of ours for
    these filters."""
    if not page_token:
        return None
    try:
        ts, last_id, token_fh = json.loads(base64.urlsafe_b64decode(page_token.encode() + b"=="))
        if token_fh != _filters_hash(filters):
            raise ValueError("filters changed")
        # a token we made holds (finite number, id string): anything else was altered
        if isinstance(ts, bool) or not isinstance(ts, (int, float)) or not math.isfinite(ts):
            raise ValueError("bad timestamp")
        if not isinstance(last_id, str):
            raise ValueError("bad id")
    except (ValueError, TypeError, RecursionError, OverflowError):
        raise ProblemError(
            400,
            "Bad request",
            "page_token is not valid for this listing (it belongs to another query or was altered)",
            type_=TYPE_BASE + "bad-page-token",
        ) from None
    return float(ts), last_id


def encode_token(last: tuple[float, str] | None, filters: dict[str, Any]) -> str | None:
    """The ``next_page_token`` after the key ``last`` (``None``: this was the last page)."""
    if last is None:
        return None
    raw = json.dumps([last[0], last[1], _filters_hash(filters)]).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def paginate(
    items: list[dict[str, Any]], page_size: int, page_token: str | None, filters: dict[str, Any]
) -> tuple[list[dict[str, Any]], str | None]:
    """Sort in-memory ``items`` newest first by ``(created_ts, id)`` and cut the page after ``page_token``
    (the same tokens as the index-backed listings)."""

    def key(d: dict[str, Any]) -> tuple[float, str]:
        return (d.get("created_ts", 0.0), d["id"])

    items = sorted(items, key=key, reverse=True)
    after = decode_token(page_token, filters)
    if after is not None:
        items = [d for d in items if key(d) < after]
    page = items[:page_size]
    return page, encode_token(key(page[-1]) if len(items) > page_size else None, filters)
