"""Per-tenant webhook secrets (service/tenants.py) and the signature check (service/webhooks.py)."""

from __future__ import annotations

import hashlib
import hmac
import threading
from pathlib import Path

import pytest

from service.tenants import WebhookSecrets
from service.webhooks import delivery_id, signature, verify


def test_a_tenant_secret_is_generated_once_and_kept_across_instances(tmp_path: Path):
    a = WebhookSecrets(tmp_path).get("alpha")
    assert a.source == "generated" and a.created_at and len(a.secret) > 40
    assert WebhookSecrets(tmp_path).get("alpha") == a  # another process on the same data directory
    assert WebhookSecrets(tmp_path).get("beta").secret != a.secret


def test_concurrent_first_reads_agree_on_one_secret(tmp_path: Path):
    seen: list[str] = []
    threads = [threading.Thread(target=lambda: seen.append(WebhookSecrets(tmp_path).get("t").secret))
               for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(seen) == 8 and len(set(seen)) == 1


def test_the_default_tenant_starts_with_the_configured_secret_until_it_rotates(tmp_path: Path):
    s = WebhookSecrets(tmp_path, fallback="configured-key")
    for tenant in (None, "default"):  # the open API's jobs (no tenant) sign like the default tenant's
        got = s.get(tenant)
        assert (got.tenant, got.secret, got.source, got.created_at) == ("default", "configured-key",
                                                                        "configured", None)
    assert s.get("alpha").secret != "configured-key"
    rotated = s.rotate(None)
    assert rotated.source == "generated" and rotated.secret != "configured-key"
    assert s.get("default") == rotated and WebhookSecrets(tmp_path, "configured-key").get(None) == rotated
    before = s.get("alpha")
    assert s.rotate("alpha").secret != before.secret and s.get("alpha").secret != before.secret


def test_tenant_names_are_checked_before_they_become_paths(tmp_path: Path):
    with pytest.raises(ValueError):
        WebhookSecrets(tmp_path).get("../etc")


def test_signature_is_the_hmac_of_timestamp_dot_body_and_verify_checks_age_and_key():
    body = b'{"id":"job_1"}'
    header = signature(body, "k", 1_700_000_000)
    mac = hmac.new(b"k", b"1700000000." + body, hashlib.sha256).hexdigest()
    assert header == f"t=1700000000,v1={mac}"
    assert verify(body, header, "k", now=1_700_000_100)
    assert not verify(body, header, "other", now=1_700_000_100)
    assert not verify(body + b" ", header, "k", now=1_700_000_100)
    assert not verify(body, header, "k", now=1_700_000_400)  # older than the 300 s tolerance
    assert not verify(body, "garbage", "k")


def test_a_delivery_id_is_stable_per_job_and_terminal_state():
    assert delivery_id("job_1", "succeeded") == delivery_id("job_1", "succeeded")
    assert len({delivery_id("job_1", "succeeded"), delivery_id("job_1", "canceled"),
                delivery_id("job_2", "succeeded")}) == 3
