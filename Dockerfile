# One image for the API and the workers (docker-compose.yml picks the command). Runs as a non-root user.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \
    SYSID_DATA_DIR=/data SYSID_HOST=0.0.0.0 SYSID_PORT=8000

WORKDIR /app
COPY pyproject.toml README.md ./
COPY sysid ./sysid
COPY service ./service
COPY worker ./worker
RUN pip install --no-cache-dir . \
    && useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin sysid \
    && mkdir -p /data && chown sysid:sysid /data

USER sysid
EXPOSE 8000
# API by default; the worker service runs `python -m worker`. Without API keys the API refuses to start on
# 0.0.0.0 unless SYSID_ALLOW_OPEN=1 (service/app.py).
CMD ["sh", "-c", "exec uvicorn service.app:create_app --factory --host ${SYSID_HOST} --port ${SYSID_PORT} --no-server-header"]
