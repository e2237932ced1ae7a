"""docker-compose.yml structure (``docker compose config`` is unavailable here: no compose plugin)."""

from __future__ import annotations

from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]


def test_compose_has_persistent_redis_api_and_scalable_workers_on_one_volume():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    assert set(services) == {"redis", "api", "worker"}
    conf = (ROOT / "deploy" / "redis.conf").read_text().split("\n")
    assert "appendonly yes" in conf and "maxmemory-policy noeviction" in conf
    assert any(v.endswith("redis.conf:ro") for v in services["redis"]["volumes"])
    assert services["worker"]["command"] == ["python", "-m", "worker"]
    assert "container_name" not in services["worker"] and "ports" not in services["worker"]  # --scale works
    for name in ("api", "worker"):
        env = services[name]["environment"]
        assert env["REDIS_URL"] == "redis://:${SYSID_BROKER_PASSWORD}@redis:6379/0"  # the password from .env
        assert env["SYSID_DATA_DIR"] == "/data"
        assert "sysid-data:/data" in services[name]["volumes"]
    assert set(compose["volumes"]) == {"broker-data", "sysid-data"}
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "OPENBLAS_NUM_THREADS=1" in dockerfile


def test_broker_is_closed_and_containers_run_unprivileged():
    """The broker requires a password, is not published on the host and keeps protected mode on; the
    image runs as a non-root user; the API's published port is the host's loopback; uvicorn sends no
    ``server`` header."""
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    redis_svc = compose["services"]["redis"]
    assert "ports" not in redis_svc and "network_mode" not in redis_svc
    assert "--requirepass" in " ".join(redis_svc["command"])
    assert redis_svc["environment"]["SYSID_BROKER_PASSWORD"].startswith("${SYSID_BROKER_PASSWORD:?")
    assert "REDISCLI_AUTH" in " ".join(redis_svc["healthcheck"]["test"])
    conf = [line.strip() for line in (ROOT / "deploy" / "redis.conf").read_text().splitlines()]
    assert "protected-mode yes" in conf and "protected-mode no" not in conf
    assert all(p.startswith("127.0.0.1:") for p in compose["services"]["api"]["ports"])
    dockerfile = (ROOT / "Dockerfile").read_text().splitlines()
    users = [line.split()[1] for line in dockerfile if line.startswith("USER ")]
    assert users and users[-1] not in ("root", "0")
    assert "--no-server-header" in dockerfile[-1]
    example = (ROOT / "deploy" / "env.example").read_text()
    assert "SYSID_BROKER_PASSWORD=" in example and "SYSID_API_KEYS=" in example
