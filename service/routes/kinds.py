"""``/v1/kinds``: the job kinds this service runs, with their params schemas."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.dependencies import SettingsDep
from service.kinds import registry
from service.routes.body import JSONBodyRoute
from service.schemas import KindInfo

router = APIRouter(prefix="/v1/kinds", tags=["kinds"], route_class=JSONBodyRoute)


@router.get("", response_model=list[KindInfo], summary="Job kinds and their params")
def list_kinds(settings: SettingsDep) -> list[dict[str, Any]]:
    return [
        {
            "name": k.name,
            "summary": k.summary,
            "inputs": list(k.inputs),
            "outputs": list(k.outputs),
            "references": list(k.references),
            "params_schema": k.params_model.model_json_schema(),
        }
        for k in registry(settings).values()
    ]
