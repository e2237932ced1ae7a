"""``/healthz`` (process up) and ``/readyz`` (broker and storage reachable)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service import queue as q
from service.dependencies import SettingsDep, StorageDep
from service.problems import TYPE_BASE, problem_response
from service.routes.body import JSONBodyRoute
from service.schemas import Health

router = APIRouter(tags=["health"], route_class=JSONBodyRoute)


@router.get("/healthz", response_model=Health, summary="The API process is up")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@router.get("/readyz", response_model=Health, summary="Broker and storage are reachable", responses={503: {}})
def readyz(storage: StorageDep, settings: SettingsDep) -> JSONResponse:
    checks: dict[str, str] = {}
    try:
        q.ping(settings)
        checks["broker"] = "ok"
    except Exception as exc:  # any failure means "not ready"
        checks["broker"] = f"unreachable: {type(exc).__name__}: {exc}"
    try:
        storage.check_writable()
        checks["storage"] = "ok"
    except OSError as exc:
        checks["storage"] = f"not writable: {exc}"
    if all(v == "ok" for v in checks.values()):
        return JSONResponse({"status": "ready", "checks": checks})
    return problem_response(
        503,
        "Service unavailable",
        "; ".join(f"{k}: {v}" for k, v in checks.items()),
        type_=TYPE_BASE + "not-ready",
        checks=checks,
    )
