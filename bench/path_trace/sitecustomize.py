"""Time stamps of named calls in every process of ``bench/trace_path.py``'s stack (a measuring aid).

Python imports ``sitecustomize`` at start-up when it is on ``sys.path``: ``bench/trace_path.py`` puts this
directory on the ``PYTHONPATH`` of the processes it starts (uvicorn, the workers and their executors)
and sets ``SYSID_TRACE_DIR``. Then, as each module of :data:`STEPS` is imported, the functions named
there are replaced by wrappers that append ``<time.time()> <label>>`` on entry and ``<label><`` on exit
to ``$SYSID_TRACE_DIR/<pid>.log`` (one ``write`` each, a few µs). Without ``SYSID_TRACE_DIR`` nothing
is changed. A name that is not found is reported on stderr and left alone.
"""

from __future__ import annotations

import functools
import importlib.abc
import importlib.machinery
import inspect
import os
import sys
import time
from collections.abc import Callable
from typing import Any

# module -> (qualified name in it, label): the steps of a job's path (each stamp is also named by the
# process it comes from: api, rq worker, executor, client)
STEPS: dict[str, list[tuple[str, str]]] = {
    "uvicorn.protocols.http.httptools_impl": [("HttpToolsProtocol.data_received", "request read")],
    "service.dependencies": [("guard", "guard")],
    "service.routes.jobs": [("_in_thread", "submission thread"), ("_json", "answer built")],
    "service.submission": [("submit", "submit")],
    "service.queue": [("UnansweredCommands.send", "broker transaction sent")],
    "service.index": [("ListingIndex.add_job", "index: job added"), ("ListingIndex.put_job", "index: row")],
    "worker.executor": [("Executor.run", "attempt handed over")],
    "worker.tasks": [
        ("run_attempt", "attempt"),
        ("_context", "context"),
        ("_result_document", "result document"),
        ("_finish", "outcome"),
        ("answer_now", "early answer"),
    ],
    "service.storage": [
        ("Storage.load_job", "load job"),
        ("Storage._install_outcome", "bundle written"),
        ("make_durable", "fsync"),
    ],
    "service.notify": [("finish", "terminal event queued")],
    "service.kinds.base": [("Curve.to_npz_bytes", "curve bytes")],
}

_DIR = os.environ.get("SYSID_TRACE_DIR")
_STARTED_AS = os.getpid()
_file: tuple[int, int, str] | None = None  # (pid, its trace file, its role)


def _role() -> str:
    if os.getpid() != _STARTED_AS:  # a forked child: an RQ worker's executor
        return "executor"
    argv = " ".join(sys.orig_argv)
    return "api" if "uvicorn" in argv else "rq worker" if "worker" in argv else "client"


def mark(label: str) -> None:
    """Append ``<time> <role>: <label>`` to this process's trace file."""
    global _file
    if _file is None or _file[0] != os.getpid():
        fd = os.open(f"{_DIR}{os.sep}{os.getpid()}.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        _file = (os.getpid(), fd, _role())
    os.write(_file[1], f"{time.time():.6f} {_file[2]}: {label}\n".encode())


def _timed(fn: Callable[..., Any], label: str) -> Callable[..., Any]:
    if inspect.iscoroutinefunction(fn):

        @functools.wraps(fn)
        async def timed_async(*args: Any, **kwargs: Any) -> Any:
            mark(label + " >")
            try:
                return await fn(*args, **kwargs)
            finally:
                mark(label + " <")

        return timed_async

    @functools.wraps(fn)
    def timed(*args: Any, **kwargs: Any) -> Any:
        mark(label + " >")
        try:
            return fn(*args, **kwargs)
        finally:
            mark(label + " <")

    return timed


def _install(module: Any) -> None:
    for qualname, label in STEPS[module.__name__]:
        *owners, name = qualname.split(".")
        owner = module
        try:
            for part in owners:
                owner = getattr(owner, part)
            setattr(owner, name, _timed(getattr(owner, name), label))
        except AttributeError:
            print(f"path_trace: {module.__name__}.{qualname} not found, not traced", file=sys.stderr)


class _Loader(importlib.abc.Loader):
    def __init__(self, loader: Any) -> None:
        self.loader = loader

    def create_module(self, spec: Any) -> Any:
        return self.loader.create_module(spec)

    def exec_module(self, module: Any) -> None:
        self.loader.exec_module(module)
        _install(module)


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name: str, path: Any, target: Any = None) -> Any:
        if name not in STEPS:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _Loader(spec.loader)
        return spec


if _DIR:
    sys.meta_path.insert(0, _Finder())
