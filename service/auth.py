"""Optional API-key authentication of the ``/v1`` routes (``SYSID_API_KEYS``).

``require_api_key`` is a router-level dependency (``create_app`` adds it to every ``/v1`` router): with no
keys configured it lets every request through (development, the default); with keys it wants one of them
as ``Authorization: Bearer <key>`` or ``X-API-Key: <key>`` and answers anything else with a ``401``
problem document and ``WWW-Authenticate: Bearer``. Missing and wrong keys get the same answer but for the
detail text. Keys are compared in constant time and never logged.

The security schemes are declared in the OpenAPI document whether or not keys are configured, so the
committed contract does not depend on the deployment.
"""

from __future__ import annotations

import hashlib
import hmac
from collections.abc import Mapping
from typing import Annotated

from fastapi import Depends
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from service.dependencies import SettingsDep
from service.problems import TYPE_BASE, ProblemError

API_KEY_HEADER = "X-API-Key"
# routes that stay open when SYSID_API_KEYS is set (as do the OpenAPI document and the docs pages)
OPEN_PATHS = frozenset({"/healthz", "/readyz"})


def is_open(path: str) -> bool:
    """Whether a route path stays open when keys are configured (the one rule ``create_app`` and
    ``routes/body.py`` both follow)."""
    return path in OPEN_PATHS
_HOW = f"send 'Authorization: Bearer <key>' (or '{API_KEY_HEADER}: <key>') with one of the server's keys"

# auto_error=False: the dependency below decides (and answers with a problem document, not FastAPI's 403)
bearer_scheme = HTTPBearer(
    auto_error=False,
    description="An API key as a bearer token: `Authorization: Bearer <key>`. "
    "Required when the server is configured with `SYSID_API_KEYS`.",
)
api_key_scheme = APIKeyHeader(
    name=API_KEY_HEADER,
    auto_error=False,
    description=f"The same API key in the `{API_KEY_HEADER}` header (an alternative to the bearer token).",
)


def _digest(key: str) -> bytes:
    # equal-length digests: compare_digest then leaks neither the content nor the length of a key
    return hashlib.sha256(key.encode("utf-8", "surrogateescape")).digest()


def key_is_valid(candidate: str, keys: tuple[str, ...]) -> bool:
    """Whether ``candidate`` is one of ``keys``, compared in constant time (every key is compared).

    Parameters
    ----------
    candidate : str
        The key a client sent.
    keys : tuple of str
        The configured keys.

    Returns
    -------
    bool
        True if ``candidate`` equals one of ``keys``.
    """
    sent = _digest(candidate)
    found = False
    for key in keys:
        found |= hmac.compare_digest(sent, _digest(key))
    return found


def unauthorized(detail: str) -> ProblemError:
    """The ``401`` problem (with ``WWW-Authenticate: Bearer``) for a request without a valid key."""
    return ProblemError(
        401,
        "Unauthorized",
        detail,
        type_=TYPE_BASE + "unauthorized",
        headers={"WWW-Authenticate": "Bearer"},
    )


def require_api_key(
    settings: SettingsDep,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
    api_key: Annotated[str | None, Depends(api_key_scheme)],
) -> None:
    """Let the request through if no keys are configured or it carries one of them; else ``401``.

    Parameters
    ----------
    settings : Settings
        The app's settings (``api_keys``).
    bearer : HTTPAuthorizationCredentials or None
        The ``Authorization: Bearer`` credentials, if sent.
    api_key : str or None
        The ``X-API-Key`` header, if sent.
    """
    check_key(settings.api_keys, bearer.credentials if bearer else None, api_key)


def check_key(keys: tuple[str, ...], bearer: str | None, api_key: str | None) -> None:
    """Raise the ``401`` problem unless ``keys`` is empty or one of the keys sent is among them.

    Parameters
    ----------
    keys : tuple of str
        The configured keys (empty: open).
    bearer, api_key : str or None
        The ``Authorization: Bearer`` credentials and the ``X-API-Key`` header, if sent.
    """
    if not keys:
        return
    sent = [c for c in (bearer, api_key) if c]
    if not sent:
        raise unauthorized(f"this API requires an API key: {_HOW}")
    valid = False
    for candidate in sent:
        valid |= key_is_valid(candidate, keys)
    if not valid:
        raise unauthorized(f"the API key sent is not valid: {_HOW}")


def check_headers(keys: tuple[str, ...], headers: Mapping[str, str]) -> None:
    """:func:`check_key` on a request's raw headers, for code that runs before FastAPI's dependencies
    (``routes/body.py`` checks the key before it reads a JSON body).

    Parameters
    ----------
    keys : tuple of str
        The configured keys (empty: open).
    headers : mapping
        The request headers (case-insensitive, as Starlette's).
    """
    scheme, _, credentials = headers.get("authorization", "").partition(" ")
    check_key(keys, credentials.strip() if scheme.lower() == "bearer" else None, headers.get(API_KEY_HEADER))
