"""``/v1/webhooks/secret``: the request's tenant's webhook secret, read and rotated.

Deliveries of a tenant's jobs are signed with that tenant's secret (``service/webhooks.py``). A tenant
reads it with ``GET`` (it is generated at the first read or delivery) and replaces it with ``POST
.../rotate``: deliveries from then on, retries included, are signed with the new one. The default tenant
(a bare key in ``SYSID_API_KEYS``, or every request of an open API) starts with ``SYSID_WEBHOOK_SECRET``
when it is set.
"""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool

from service.dependencies import BaseStorageDep, PrincipalDep, SettingsDep
from service.routes.body import JSONBodyRoute
from service.schemas import WebhookSecretView
from service.tenants import WebhookSecret, WebhookSecrets

router = APIRouter(prefix="/v1/webhooks", tags=["webhooks"], route_class=JSONBodyRoute)


def _secrets(storage: BaseStorageDep, settings: SettingsDep) -> WebhookSecrets:
    return WebhookSecrets(storage.root, settings.webhook_secret)


def _view(s: WebhookSecret) -> WebhookSecretView:
    return WebhookSecretView(**s.to_dict())


@router.get("/secret", response_model=WebhookSecretView, summary="The tenant's webhook secret")
async def get_secret(
    principal: PrincipalDep, storage: BaseStorageDep, settings: SettingsDep
) -> WebhookSecretView:
    """The key of the HMAC-SHA256 ``X-Sysid-Signature`` of this tenant's webhook deliveries."""
    return _view(await run_in_threadpool(_secrets(storage, settings).get, principal.tenant))


@router.post(
    "/secret/rotate", response_model=WebhookSecretView, summary="Replace the tenant's webhook secret"
)
async def rotate_secret(
    principal: PrincipalDep, storage: BaseStorageDep, settings: SettingsDep
) -> WebhookSecretView:
    """A new random secret for this tenant; every delivery from now on (retries too) is signed with it."""
    return _view(await run_in_threadpool(_secrets(storage, settings).rotate, principal.tenant))
