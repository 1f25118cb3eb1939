# The ecplan stack: `docker compose up --build`, more solvers with `--scale worker=N`.
# Results live in Redis (ECPLAN_RESULT_STORE redis, the default: a week's TTL, like the job
# records), kept across restarts by its append-only file on redis-data. For results on disk
# instead, edit this file: add ECPLAN_RESULT_STORE: disk and ECPLAN_DATA_DIR: /data to
# x-ecplan-env below and mount one shared volume at /data on the api and the workers (the
# shell's ECPLAN_RESULT_STORE does not reach the containers; only the variables below do).
x-ecplan-env: &ecplan-env
  ECPLAN_REDIS_URL: redis://redis:6379/0
  ECPLAN_API_KEYS: ${ECPLAN_API_KEYS:-}
  ECPLAN_API_KEY: ${ECPLAN_API_KEY:-}
  ECPLAN_TIME_LIMIT_MAX_S: ${ECPLAN_TIME_LIMIT_MAX_S:-3600}

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes", "--appendfsync", "everysec"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build: .
    image: ecplan:latest
    command: ["ecplan", "api", "--host", "0.0.0.0", "--port", "8000"]
    environment: *ecplan-env
    ports:
      - "${ECPLAN_API_PORT:-8000}:8000"
    depends_on:
      redis:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 5
    restart: unless-stopped

  worker:
    image: ecplan:latest
    # --precompile: A.2's grids compiled into the shared cache before the first job (a
    # solve compiles only what fits beside its stages; ~30 s on the first start, then loaded)
    command: ["ecplan", "worker", "--concurrency", "1", "--name", "ecplan@%h", "--precompile", "capsule_gripper"]
    environment:
      <<: *ecplan-env
      OMP_NUM_THREADS: "1"
      OPENBLAS_NUM_THREADS: "1"
      MKL_NUM_THREADS: "1"
      # compiled stage functions, shared by every worker and kept across restarts
      ECPLAN_COMPILE_CACHE: /cache
    volumes:
      - compile-cache:/cache
    depends_on:
      redis:
        condition: service_healthy
      api:
        condition: service_started
    healthcheck:
      test: ["CMD-SHELL", "celery -A worker.celery_app inspect ping -d ecplan@$$HOSTNAME --timeout 5"]
      interval: 30s
      timeout: 15s
      retries: 3
      start_period: 120s
    stop_grace_period: 60s
    restart: unless-stopped

  viewer:
    image: ecplan:latest
    command: ["ecplan", "viewer", "--api", "http://api:8000", "--host", "0.0.0.0", "--port", "8080"]
    environment: *ecplan-env
    ports:
      - "${ECPLAN_VIEWER_PORT:-8080}:8080"
    depends_on:
      api:
        condition: service_healthy
    restart: unless-stopped

volumes:
  redis-data:
  compile-cache:
