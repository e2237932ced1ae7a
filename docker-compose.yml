# Broker + API + workers sharing one data volume. Secrets come from .env (see deploy/env.example):
#   cp deploy/env.example .env  # fill in SYSID_BROKER_PASSWORD and SYSID_API_KEYS
#   docker compose up -d --scale worker=4
# The broker is reachable on the compose network only (no published port) and requires the password.
# Workers on other machines: run the same image with `python -m worker`, the same REDIS_URL and the
# same data volume mounted at /data (README "Deployment").
services:
  redis:
    image: redis:7
    command: ["sh", "-c", "exec redis-server /usr/local/etc/redis/redis.conf --requirepass \"$$SYSID_BROKER_PASSWORD\""]
    environment:
      SYSID_BROKER_PASSWORD: ${SYSID_BROKER_PASSWORD:?set SYSID_BROKER_PASSWORD in .env (deploy/env.example)}
    volumes:
      - ./deploy/redis.conf:/usr/local/etc/redis/redis.conf:ro
      - broker-data:/data
    healthcheck:
      test: ["CMD-SHELL", "REDISCLI_AUTH=\"$$SYSID_BROKER_PASSWORD\" redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build: .
    image: sysid-service:latest
    environment:
      REDIS_URL: redis://:${SYSID_BROKER_PASSWORD}@redis:6379/0
      SYSID_DATA_DIR: /data
      SYSID_PORT: "8000"
      SYSID_API_KEYS: ${SYSID_API_KEYS:-}  # tenant:key entries from .env; empty = open (needs SYSID_ALLOW_OPEN)
      SYSID_ALLOW_OPEN: ${SYSID_ALLOW_OPEN:-0}
    ports:
      - "127.0.0.1:8000:8000"  # loopback of the host; put a TLS proxy in front to expose it
    volumes:
      - sysid-data:/data
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz')"]
      interval: 10s
      timeout: 3s
      retries: 5
    restart: unless-stopped

  worker:
    image: sysid-service:latest
    command: ["python", "-m", "worker"]
    environment:
      REDIS_URL: redis://:${SYSID_BROKER_PASSWORD}@redis:6379/0
      SYSID_DATA_DIR: /data
      SYSID_WORKERS: "1"  # RQ workers per container; scale with --scale worker=N
    volumes:
      - sysid-data:/data
    depends_on:
      redis:
        condition: service_healthy
      api:
        condition: service_started
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  broker-data:
  sysid-data:
