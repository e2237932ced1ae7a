# Broker + API + workers sharing one data volume.
#   docker compose up -d --scale worker=4
# Workers on other machines: run the same image with `python -m worker`, the same REDIS_URL and the
# same data volume mounted at /data (README "Deployment").
services:
  redis:
    image: redis:7
    command: ["redis-server", "/usr/local/etc/redis/redis.conf"]
    volumes:
      - ./deploy/redis.conf:/usr/local/etc/redis/redis.conf:ro
      - broker-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build: .
    image: sysid-service:latest
    environment:
      REDIS_URL: redis://redis:6379/0
      SYSID_DATA_DIR: /data
      SYSID_PORT: "8000"
      SYSID_API_KEYS: ${SYSID_API_KEYS:-}  # comma-separated keys from the host's environment; empty = open
    ports:
      - "8000:8000"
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
      REDIS_URL: redis://redis:6379/0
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
