"""The job-kind registry: one module per kind, one line per kind below (docs/adding-a-kind.md)."""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING

from service.kinds.base import (
    Curve,
    JobCanceled,
    JobContext,
    JobKind,
    KindParams,
    RecordInfo,
    SubmissionError,
)

if TYPE_CHECKING:
    from service.settings import Settings

# name -> module defining KIND. Registering a kind = adding its line here.
KIND_MODULES: dict[str, str] = {
    "order_sweep": "service.kinds.order_sweep",
    "lp_check": "service.kinds.lp_check",
    "closed_loop_subspace": "service.kinds.closed_loop_subspace",
}

# Registered only when SYSID_TEST_KINDS=1 (tests, demos).
TEST_KIND_MODULES: dict[str, str] = {
    "sleep": "service.kinds.testing",
}

_cache: dict[str, JobKind] = {}


def registry(settings: Settings | None = None) -> dict[str, JobKind]:
    """All kinds enabled by ``settings`` (default: the process settings) by name; imported on first use."""
    from service.settings import get_settings

    modules = dict(KIND_MODULES)
    if (settings or get_settings()).test_kinds:
        modules.update(TEST_KIND_MODULES)
    out = {}
    for name, module in modules.items():
        if name not in _cache:
            kind = import_module(module).KIND
            if kind.name != name:
                raise RuntimeError(f"{module}.KIND.name is {kind.name!r}, registered as {name!r}")
            _cache[name] = kind
        out[name] = _cache[name]
    return out


def get_kind(name: str, settings: Settings | None = None) -> JobKind | None:
    """The kind called ``name`` if ``settings`` enable it, or None."""
    return registry(settings).get(name)


__all__ = [
    "Curve",
    "JobCanceled",
    "JobContext",
    "JobKind",
    "KindParams",
    "RecordInfo",
    "SubmissionError",
    "get_kind",
    "registry",
]
