"""FastAPI dependencies shared by the routers: the app's settings and storage."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.settings import Settings
from service.storage import Storage


def get_app_settings(request: Request) -> Settings:
    """The settings the app was created with (``create_app`` puts them in ``app.state``)."""
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]


def get_storage(request: Request) -> Storage:
    """The storage the app was created on (``create_app`` puts it in ``app.state``)."""
    return request.app.state.storage


StorageDep = Annotated[Storage, Depends(get_storage)]
