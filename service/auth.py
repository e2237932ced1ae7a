"""Optional API-key authentication of the ``/v1`` routes (``SYSID_API_KEYS``, ``SYSID_API_KEYS_FILE``).

``authenticate`` is the first check of the guard every ``/v1`` router depends on (``create_app``,
``service.dependencies.guard``): with no keys configured it lets every request through as the open principal
(development, the default); with keys it wants one of them as ``Authorization: Bearer <key>`` or
``X-API-Key: <key>`` and answers anything else with a ``401`` problem document and ``WWW-Authenticate:
Bearer``. Missing and wrong keys get the same answer but for the detail text. Keys are compared in constant
time and never logged. A valid key names its tenant (service/tenants.py); the request's ``Principal`` is
kept in ``request.state.principal``, where routes find it (``service.dependencies.PrincipalDep``).

The security schemes are declared in the OpenAPI document whether or not keys are configured, so the
committed contract does not depend on the deployment.
"""

from __future__ import annotations

import hmac
from collections.abc import Mapping
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from service.problems import TYPE_BASE, ProblemError
from service.tenants import OPEN, KeyRing, Principal, digest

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
    sent = digest(candidate)
    found = False
    for key in keys:
        found |= hmac.compare_digest(sent, digest(key))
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


BearerDep = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)]
APIKeyDep = Annotated[str | None, Depends(api_key_scheme)]


def authenticate(
    request: Request, bearer: HTTPAuthorizationCredentials | None, api_key: str | None
) -> Principal:
    """The request's principal: the open one if no keys are configured, else the tenant of its key; ``401``.

    The principal is kept in ``request.state.principal``; one already there (``routes/body.py`` checks the
    key before it reads a JSON body, with :func:`check_headers`) is taken as it is.

    Parameters
    ----------
    request : Request
        The request (its app's ``state.keys`` is the key ring).
    bearer : HTTPAuthorizationCredentials or None
        The ``Authorization: Bearer`` credentials, if sent (``bearer_scheme``).
    api_key : str or None
        The ``X-API-Key`` header, if sent (``api_key_scheme``).

    Returns
    -------
    Principal
        Who sent the request.
    """
    state = request.state
    principal = getattr(state, "principal", None)
    if principal is None:
        principal = check_key(request.app.state.keys, bearer.credentials if bearer else None, api_key)
        state.principal = principal
    return principal


def check_key(keys: KeyRing, bearer: str | None, api_key: str | None) -> Principal:
    """The principal of the keys sent; raise the ``401`` problem unless ``keys`` is empty or one matches.

    Parameters
    ----------
    keys : KeyRing
        The configured keys (none: open).
    bearer, api_key : str or None
        The ``Authorization: Bearer`` credentials and the ``X-API-Key`` header, if sent.

    Returns
    -------
    Principal
        ``OPEN`` without keys configured, else the key's tenant.
    """
    if not keys.configured:
        return OPEN
    sent = [c for c in (bearer, api_key) if c]
    if not sent:
        raise unauthorized(f"this API requires an API key: {_HOW}")
    tenant = key = None
    for candidate in sent:
        found = keys.lookup(candidate)
        if found is not None and tenant is None:
            tenant, key = found, candidate
    if tenant is None:
        raise unauthorized(f"the API key sent is not valid: {_HOW}")
    return keys.principal(tenant, key)


def check_headers(keys: KeyRing, headers: Mapping[str, str]) -> Principal:
    """:func:`check_key` on a request's raw headers, for code that runs before FastAPI's dependencies
    (``routes/body.py`` checks the key before it reads a JSON body).

    Parameters
    ----------
    keys : KeyRing
        The configured keys (none: open).
    headers : mapping
        The request headers (case-insensitive, as Starlette's).

    Returns
    -------
    Principal
        Who sent the request.
    """
    scheme, _, credentials = headers.get("authorization", "").partition(" ")
    return check_key(
        keys, credentials.strip() if scheme.lower() == "bearer" else None, headers.get(API_KEY_HEADER)
    )
