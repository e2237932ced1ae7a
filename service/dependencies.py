"""FastAPI dependencies shared by the routers: the guard of every ``/v1`` router, the request's principal,
the app's settings and storage (as the request's tenant sees it).

The guard is the routers' one dependency: the key check (``401``), the free-space reserve for writes
(``507``) and the key's rate and the tenant's quotas (``429``, ``503``) run in it one after the other, in
that order. FastAPI solves every dependency of a request's tree on its own, and a cached one again with
its sub-dependencies, so three router dependencies that each took the principal cost about a dozen solves
a request; the guard keeps the principal in ``request.state`` and the dependencies below read it there.

They are ``async`` because they do no blocking I/O: FastAPI calls a synchronous dependency in its thread
pool, a hand-off per dependency per request.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.auth import APIKeyDep, BearerDep, authenticate, check_headers
from service.diskspace import require_free_space
from service.quotas import enforce
from service.settings import Settings
from service.storage import Storage
from service.tenants import Principal, TenantStorage


async def guard(request: Request, bearer: BearerDep, api_key: APIKeyDep) -> Principal:
    """The dependency of every ``/v1`` router: who sent the request, if it may (``create_app``).

    The security schemes it takes (``bearer``, ``api_key``) are what the OpenAPI document declares for
    every ``/v1`` operation.

    Parameters
    ----------
    request : Request
        The request.
    bearer : HTTPAuthorizationCredentials or None
        The ``Authorization: Bearer`` credentials, if sent.
    api_key : str or None
        The ``X-API-Key`` header, if sent.

    Returns
    -------
    Principal
        Who sent the request (also in ``request.state.principal``).
    """
    principal = authenticate(request, bearer, api_key)
    require_free_space(request)
    await enforce(request, principal)
    return principal


def principal_of(request: Request) -> Principal:
    """The request's principal: the guard's (``request.state``), or the key check's on its headers for a
    route outside the guarded routers."""
    principal = getattr(request.state, "principal", None)
    if principal is None:
        principal = request.state.principal = check_headers(request.app.state.keys, request.headers)
    return principal


async def get_principal(request: Request) -> Principal:
    """Who sent the request (see :func:`principal_of`)."""
    return principal_of(request)


PrincipalDep = Annotated[Principal, Depends(get_principal)]


async def get_app_settings(request: Request) -> Settings:
    """The settings the app was created with (``create_app`` puts them in ``app.state``)."""
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]


async def get_base_storage(request: Request) -> Storage:
    """The storage the app was created on (``create_app`` puts it in ``app.state``), every tenant's."""
    return request.app.state.storage


BaseStorageDep = Annotated[Storage, Depends(get_base_storage)]


def storage_of(request: Request) -> TenantStorage:
    """The storage as the request's principal sees it (service/tenants.py), for a route that takes the
    request itself rather than ``StorageDep`` (each dependency is solved on its own, per request)."""
    return TenantStorage(request.app.state.storage, principal_of(request))


async def get_storage(request: Request) -> TenantStorage:
    """The storage as the request's principal sees it (service/tenants.py)."""
    return storage_of(request)


StorageDep = Annotated[Storage, Depends(get_storage)]
