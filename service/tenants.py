"""API keys mapped to tenants: who a request is (``Principal``) and what it may see.

Keys come from ``SYSID_API_KEYS`` (comma-separated ``tenant:key`` entries; a bare ``key`` belongs to the
tenant ``default``) and from ``SYSID_API_KEYS_FILE`` (one entry a line: ``tenant:key`` or
``tenant:sha256:<64 hex digits>``, ``#`` comments). Only SHA-256 digests are kept in memory; the file is
re-read when its modification time or size changes (checked at most once a second), so keys are added,
rotated and revoked without a restart. A file that cannot be read or parsed on reload keeps the previous
keys (logged).

Tenants named in ``SYSID_ADMIN_TENANTS`` (default ``admin``) see every tenant's objects. With no keys at
all the API is open: every request is the open principal, which sees everything (local use).

Each tenant has its own webhook secret (:class:`WebhookSecrets`): the key of the HMAC-SHA256 signature of
its jobs' webhook deliveries (worker/webhooks.py). It is generated when first needed, read by the tenant
with ``GET /v1/webhooks/secret`` and replaced with ``POST /v1/webhooks/secret/rotate``.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import io
import logging
import os
import re
import secrets
import threading
import time
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from service.storage import ColumnFile, NotFound, RecordData, Storage, atomic_write_json, read_json

log = logging.getLogger("sysid.tenants")

DEFAULT_TENANT = "default"
_TENANT_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_HEX_RE = re.compile(r"^[0-9a-fA-F]{64}$")


@dataclass(frozen=True)
class Principal:
    """Who sent a request: a tenant (``None`` in open mode) and whether it may see every tenant."""

    tenant: str | None
    admin: bool = False
    key_id: str | None = None  # a short digest of the key (rate limits), never the key

    def sees(self, owner: str | None) -> bool:
        """Whether an object owned by ``owner`` (its stored ``tenant``) is visible to this principal."""
        return self.admin or self.tenant is None or owner == self.tenant

    @property
    def scope(self) -> str | None:
        """The tenant that listings are restricted to (``None``: all tenants)."""
        return None if self.admin else self.tenant

    def to_dict(self) -> dict[str, object]:
        return {"tenant": self.tenant, "admin": self.admin, "key_id": self.key_id}


OPEN = Principal(None, admin=True)


def digest(key: str) -> bytes:
    """The SHA-256 digest of a key (what is kept and compared)."""
    return hashlib.sha256(key.encode("utf-8", "surrogateescape")).digest()


def parse_entry(entry: str) -> tuple[str, bytes]:
    """``tenant:key``, ``tenant:sha256:<hex>`` or a bare ``key`` -> (tenant, digest of the key).

    Parameters
    ----------
    entry : str
        One key entry (stripped).

    Returns
    -------
    tuple of (str, bytes)
        The tenant and the key's SHA-256 digest.
    """
    tenant, sep, rest = entry.partition(":")
    if not sep:
        return DEFAULT_TENANT, digest(entry)
    if not _TENANT_RE.match(tenant) or not rest:
        raise ValueError(f"key entry for tenant {tenant[:64]!r}: a tenant is 1-64 letters, digits, _ or -, "
                         "followed by ':' and the key")
    algo, sep2, hexdigest = rest.partition(":")
    if sep2 and algo == "sha256":
        if not _HEX_RE.match(hexdigest):
            raise ValueError(f"key entry for tenant {tenant!r}: sha256: wants 64 hex digits")
        return tenant, bytes.fromhex(hexdigest)
    return tenant, digest(rest)


def parse_file(text: str) -> list[tuple[str, bytes]]:
    """The entries of a keys file (blank lines and ``#`` comments skipped)."""
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            out.append(parse_entry(line))
        except ValueError as exc:
            raise ValueError(f"line {n}: {exc}") from None
    return out


class KeyRing:
    """The key digests -> tenants table of one app (environment entries plus the keys file)."""

    def __init__(
        self,
        env_entries: tuple[str, ...] = (),
        file: Path | None = None,
        admin_tenants: frozenset[str] = frozenset({"admin"}),
        check_every_s: float = 1.0,
    ) -> None:
        self._env = [parse_entry(e) for e in env_entries]
        self.file = Path(file) if file else None
        self.admin_tenants = admin_tenants
        self.check_every_s = check_every_s
        self._file_entries: list[tuple[str, bytes]] = []
        self._stamp: tuple[float, int] | None = None
        self._last_check = float("-inf")
        self._lock = threading.Lock()
        if self.file is not None:
            self._load_file(strict=True)

    @property
    def configured(self) -> bool:
        """Whether any key is configured (else the API is open)."""
        self._maybe_reload()
        return bool(self._env or self._file_entries or self.file is not None)

    def __len__(self) -> int:
        return len(self._env) + len(self._file_entries)

    def tenants(self) -> set[str]:
        return {t for t, _ in self._env + self._file_entries}

    def _load_file(self, strict: bool) -> None:
        assert self.file is not None
        try:
            st = self.file.stat()
            stamp = (st.st_mtime, st.st_size)
            if stamp == self._stamp:
                return
            entries = parse_file(self.file.read_text(encoding="utf-8"))
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            if strict:
                raise RuntimeError(f"SYSID_API_KEYS_FILE {self.file}: {exc}") from None
            log.error("keys file %s not reloaded (keeping %d keys): %s", self.file, len(self._file_entries),
                      exc)
            return
        old = len(self._file_entries)
        self._file_entries, self._stamp = entries, stamp
        if not strict:
            log.info("keys file %s reloaded: %d keys (was %d)", self.file, len(entries), old)

    def _maybe_reload(self) -> None:
        if self.file is None or time.monotonic() - self._last_check < self.check_every_s:
            return
        with self._lock:
            if time.monotonic() - self._last_check >= self.check_every_s:
                self._last_check = time.monotonic()
                self._load_file(strict=False)

    def lookup(self, candidate: str) -> str | None:
        """The tenant of ``candidate`` (compared in constant time against every entry), or ``None``."""
        self._maybe_reload()
        sent = digest(candidate)
        found: str | None = None
        for tenant, d in self._env + self._file_entries:
            if hmac.compare_digest(sent, d):
                found = found or tenant
        return found

    def principal(self, tenant: str, key: str | None = None) -> Principal:
        """The principal of ``tenant`` (``key``: the key it sent, for its rate limit's id)."""
        key_id = digest(key).hex()[:16] if key is not None else None
        return Principal(tenant, admin=tenant in self.admin_tenants, key_id=key_id)


@dataclass(frozen=True)
class WebhookSecret:
    """A tenant's webhook secret: the key, since when, and where it comes from.

    ``source`` is ``"generated"`` (made by the service, kept in the data directory) or ``"configured"``
    (the default tenant's ``SYSID_WEBHOOK_SECRET``, until that tenant rotates it).
    """

    tenant: str
    secret: str
    created_at: str | None
    source: str

    def to_dict(self) -> dict[str, object]:
        return {"tenant": self.tenant, "secret": self.secret, "created_at": self.created_at,
                "source": self.source}


class WebhookSecrets:
    """Per-tenant webhook secrets, kept in ``<data dir>/tenants/<tenant>/webhook_secret.json``.

    The secret of a tenant is, in this order: the one stored for it; for the default tenant (also the
    open API's jobs, whose tenant is ``None``) the service-wide ``fallback`` (``SYSID_WEBHOOK_SECRET``)
    when it is set; else a new random one, stored at once (the first process to store it wins, so the
    API and the workers of one data directory agree). A rotation stores a new one in its place.

    Parameters
    ----------
    root : Path
        The data directory.
    fallback : str
        The default tenant's secret while it has none stored ("" = none).
    """

    FILE = "webhook_secret.json"

    def __init__(self, root: Path, fallback: str = "") -> None:
        self.root = Path(root)
        self.fallback = fallback

    @staticmethod
    def tenant_name(tenant: str | None) -> str:
        """The tenant whose secret signs a job of ``tenant`` (the open API's jobs: the default tenant)."""
        name = tenant or DEFAULT_TENANT
        if not _TENANT_RE.match(name):
            raise ValueError(f"not a tenant name: {name[:64]!r}")
        return name

    def _path(self, name: str) -> Path:
        return self.root / "tenants" / name / self.FILE

    def _stored(self, name: str) -> WebhookSecret | None:
        try:
            value = read_json(self._path(name))
        except (NotFound, ValueError, OSError):
            return None
        if not isinstance(value, dict) or not isinstance(value.get("secret"), str) or not value["secret"]:
            return None
        return WebhookSecret(name, value["secret"], value.get("created_at"), "generated")

    @staticmethod
    def _new(name: str) -> WebhookSecret:
        created = datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")
        return WebhookSecret(name, "whsec_" + secrets.token_urlsafe(32), created, "generated")

    def get(self, tenant: str | None) -> WebhookSecret:
        """The secret that signs ``tenant``'s deliveries (generated and stored if it has none yet)."""
        name = self.tenant_name(tenant)
        stored = self._stored(name)
        if stored is not None:
            return stored
        if name == DEFAULT_TENANT and self.fallback:
            return WebhookSecret(name, self.fallback, None, "configured")
        new = self._new(name)
        path = self._path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
        atomic_write_json(tmp, {"secret": new.secret, "created_at": new.created_at})
        try:
            os.link(tmp, path)  # only if none is there: another process may have stored one meanwhile
        except FileExistsError:
            pass
        finally:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        return self._stored(name) or new

    def rotate(self, tenant: str | None) -> WebhookSecret:
        """Replace ``tenant``'s secret with a new random one (the next delivery is signed with it)."""
        name = self.tenant_name(tenant)
        new = self._new(name)
        atomic_write_json(self._path(name), {"secret": new.secret, "created_at": new.created_at})
        log.info("webhook secret of tenant %s rotated", name)
        return new


class TenantStorage:
    """The storage as one principal sees it: another tenant's record or job is ``NotFound``, listings hold
    the principal's own objects (all of them for an admin or the open principal), and what it creates is
    stamped with its tenant. Everything else is the shared ``Storage`` (its locks are per process)."""

    def __init__(self, base: Storage, principal: Principal) -> None:
        self.base = base
        self.principal = principal

    def __getattr__(self, name: str) -> Any:
        return getattr(self.base, name)

    @property
    def tenant(self) -> str | None:
        """The tenant that owns what this view creates (``None`` in open mode)."""
        return self.principal.tenant

    def _visible(self, doc: dict[str, Any], ident: str) -> dict[str, Any]:
        if not self.principal.sees(doc.get("tenant")):
            raise NotFound(ident)
        return doc

    # records
    def record_summary(self, record_id: str) -> dict[str, Any]:
        return self._visible(self.base.record_summary(record_id), record_id)

    def record_arrays(self, record_id: str) -> dict[str, np.ndarray]:
        self.record_summary(record_id)
        return self.base.record_arrays(record_id)

    def write_record_data(self, arrays: list[np.ndarray]) -> RecordData:
        return self.base.write_record_data(arrays)

    def new_column_file(self, n_columns: int, capacity: int) -> ColumnFile | None:
        return self.base.new_column_file(n_columns, capacity)

    def column_record_data(
        self, columns: ColumnFile, order: list[int], arrays: list[np.ndarray]
    ) -> RecordData | None:
        return self.base.column_record_data(columns, order, arrays)

    def save_record(
        self,
        record_id: str,
        summary: dict[str, Any],
        arrays: list[np.ndarray],
        data: RecordData | None = None,
    ) -> None:
        self.base.save_record(record_id, {**summary, "tenant": self.tenant}, arrays, data)

    def list_records(self) -> list[dict[str, Any]]:
        return [s for s in self.base.list_records() if self.principal.sees(s.get("tenant"))]

    def page_records(self, after: Any, limit: int) -> tuple[list[dict[str, Any]], Any]:
        return self.base.page_records(after, limit, tenant=self.principal.scope)

    def delete_record(self, record_id: str) -> None:
        self.record_summary(record_id)
        self.base.delete_record(record_id)

    # jobs
    def load_job(self, job_id: str) -> dict[str, Any]:
        return self._visible(self.base.load_job(job_id), job_id)

    def create_job(self, doc: dict[str, Any], *, durable: bool = True) -> bool:
        doc["tenant"] = self.tenant
        return self.base.create_job(doc, durable=durable)

    def make_job_durable(self, doc: dict[str, Any]) -> None:
        self.base.make_job_durable(doc)

    def list_jobs(self) -> list[dict[str, Any]]:
        return [d for d in self.base.list_jobs() if self.principal.sees(d.get("tenant"))]

    def page_jobs(self, filters: dict[str, Any], after: Any, limit: int) -> tuple[list[dict[str, Any]], Any]:
        return self.base.page_jobs(filters, after, limit, tenant=self.principal.scope)

    def update_job(self, job_id: str, change: Any, **kw: Any) -> dict[str, Any]:
        self.load_job(job_id)
        return self.base.update_job(job_id, change, **kw)

    def delete_job(self, job_id: str) -> None:
        self.load_job(job_id)
        self.base.delete_job(job_id)

    def result_bytes(self, job_id: str) -> bytes:
        self.load_job(job_id)
        return self.base.result_bytes(job_id)

    def curve_names(self, job_id: str) -> list[str]:
        self.load_job(job_id)
        return self.base.curve_names(job_id)

    def curve_file(self, job_id: str, name: str) -> io.BytesIO:
        self.load_job(job_id)
        return self.base.curve_file(job_id, name)

    def artifact_names(self, job_id: str) -> list[str]:
        self.load_job(job_id)
        return self.base.artifact_names(job_id)

    def artifact_size(self, job_id: str, name: str) -> int:
        self.load_job(job_id)
        return self.base.artifact_size(job_id, name)

    def artifact_bytes(self, job_id: str, name: str) -> bytes:
        self.load_job(job_id)
        return self.base.artifact_bytes(job_id, name)
