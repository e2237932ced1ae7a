"""The one exception the client raises: an RFC 9457 problem document, or an unreachable service."""

from __future__ import annotations

from typing import Any


class ApiError(Exception):
    """A request the service refused (a problem document) or could not answer.

    Attributes
    ----------
    status : int or None
        The HTTP status; ``None`` when the service could not be reached (after the retries).
    title, detail : str
        The problem's title and detail.
    errors : list of dict
        Field-level problems (``loc``, ``msg``, ``type``), empty when there are none.
    type : str
        The problem type URI (``about:blank`` when the body was not a problem document).
    body : dict
        The whole problem document (extension members such as ``status_now`` included).
    """

    def __init__(
        self,
        status: int | None,
        title: str,
        detail: str = "",
        errors: list[dict[str, Any]] | None = None,
        type_: str = "about:blank",
        body: dict[str, Any] | None = None,
    ) -> None:
        self.status = status
        self.title = title
        self.detail = detail
        self.errors = list(errors or [])
        self.type = type_
        self.body = dict(body or {})
        super().__init__(str(self))

    def __str__(self) -> str:
        head = f"{self.status} {self.title}" if self.status is not None else self.title
        text = f"{head}: {self.detail}" if self.detail else head
        for e in self.errors[:5]:
            loc = ".".join(str(p) for p in e.get("loc", []))
            text += f"\n  {loc}: {e.get('msg', '')}"
        return text

    @classmethod
    def from_response(cls, status: int, body: Any, reason: str = "") -> ApiError:
        """The error of a response with status ``status`` and (decoded JSON or text) ``body``."""
        if isinstance(body, dict) and "title" in body:
            return cls(
                status,
                str(body.get("title")),
                str(body.get("detail") or ""),
                body.get("errors") or [],
                str(body.get("type") or "about:blank"),
                body,
            )
        return cls(status, reason or "HTTP error", str(body)[:500])
