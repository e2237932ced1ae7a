"""FastAPI dependencies shared by the routers: the app's settings and storage (as the request's tenant
sees it).

They are ``async`` because they do no I/O: FastAPI calls a synchronous dependency in its thread pool,
a hand-off per dependency per request.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.auth import PrincipalDep
from service.settings import Settings
from service.storage import Storage
from service.tenants import TenantStorage


async def get_app_settings(request: Request) -> Settings:
    """The settings the app was created with (``create_app`` puts them in ``app.state``)."""
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]


async def get_base_storage(request: Request) -> Storage:
    """The storage the app was created on (``create_app`` puts it in ``app.state``), every tenant's."""
    return request.app.state.storage


BaseStorageDep = Annotated[Storage, Depends(get_base_storage)]


async def get_storage(request: Request, principal: PrincipalDep) -> TenantStorage:
    """The storage as the request's principal sees it (service/tenants.py)."""
    return TenantStorage(request.app.state.storage, principal)


StorageDep = Annotated[Storage, Depends(get_storage)]
