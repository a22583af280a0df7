# Sideview behind a job queue: API replicas, scalable workers (`--scale worker=N`), Redis with AOF
# (fsync on every write: a job accepted with a 202 survives a Redis crash).
# Configuration is by environment only (SIDEVIEW_* variables, see service/settings.py).
name: sideview

x-sideview-env: &sideview-env
  SIDEVIEW_REDIS_URL: redis://redis:6379/0
  SIDEVIEW_MAX_UPLOAD_BYTES: "268435456"
  SIDEVIEW_MAX_PIXELS: "100000000"
  SIDEVIEW_LOG_LEVEL: INFO

services:
  api:
    build: .
    image: sideview:latest
    command: ["python", "-m", "uvicorn", "service.app:app", "--host", "0.0.0.0", "--port", "8000", "--workers", "4"]
    environment:
      <<: *sideview-env
    ports:
      - "8000:8000"
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2).status == 200 else 1)"]
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 20s
    restart: unless-stopped

  worker:
    image: sideview:latest
    build: .
    command: ["python", "-m", "service.worker"]
    # A busy worker finishes its job before it stops (else the job is retried later).
    stop_grace_period: 120s
    environment:
      <<: *sideview-env
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-m", "service.worker", "--check"]
      interval: 30s
      timeout: 5s
      retries: 3
      start_period: 20s
    restart: unless-stopped

  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "always"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

volumes:
  redis-data:
