"""Property-based fuzzing of the whole HTTP contract (``/openapi.json``) with schemathesis.

Runs the schemathesis CLI (all phases: examples, coverage, fuzzing, stateful) against a stack of its own
(its records and jobs do not disturb the other API tests), with a fixed seed and bounded examples, and
every default check but ``positive_data_acceptance``: that check expects any schema-valid request to
succeed, but this API rightly refuses some with a 4xx problem the schema cannot express (a ``record_id``
that does not exist, channels of unequal length, an altered ``page_token``, a PRBS longer than
``SYSID_MAX_SAMPLES``). Everything else must hold: no 5xx, documented status codes and content types,
responses matching their schemas, negative data rejected, ``Allow`` on 405, and (the stack has an API
key) the operations that answered 2xx under fuzzing refusing the same requests without it
(``ignored_auth``; service/tests/test_auth.py sweeps every ``/v1`` operation).
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from api_tests.stack import Stack

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
FUZZ_KEY = "fuzz-key-1"

pytestmark = pytest.mark.skipif(
    not SCHEMATHESIS.exists() and shutil.which("schemathesis") is None,
    reason="schemathesis is not installed (pip install -e '.[dev]')",
)


@pytest.fixture(scope="module")
def fuzz_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    # small sample limit: fuzzed PRBS/uploads stay small, so each request answers fast
    # and an API key: schemathesis' ignored_auth check then replays its 2xx requests without it
    small = {"SYSID_MAX_SAMPLES": "100000", "SYSID_API_KEYS": FUZZ_KEY}
    with Stack(tmp_path_factory.mktemp("sysid-fuzz"), workers=1, extra_env=small) as s:
        yield s


def test_schemathesis_finds_nothing(fuzz_stack: Stack, tmp_path: Path) -> None:
    exe = str(SCHEMATHESIS) if SCHEMATHESIS.exists() else shutil.which("schemathesis")
    cmd = [
        exe,
        "run",
        f"{fuzz_stack.url}/openapi.json",
        "--max-examples",
        "30",
        "--seed",
        "1",
        "--workers",
        "1",
        "--exclude-checks",
        "positive_data_acceptance",
        "--exclude-path",
        "/v1/events",  # an endless stream (up to its duration) by design
        "--request-timeout",
        "30",
        "--suppress-health-check",
        "all",  # a loaded CI machine must not turn hypothesis' speed health checks into failures
        "--generation-database",
        ":memory:",
        "--no-color",
        "--header",
        f"Authorization: Bearer {FUZZ_KEY}",
    ]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-8000:]
    assert "Traceback" not in (fuzz_stack.data_dir / "api.log").read_text(errors="replace")
