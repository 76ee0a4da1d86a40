# The scaled-out layout: PostgreSQL registry, Redis broker, a one-shot migration, the API, and
# workers that scale independently. Run from the repository root:
#
#   docker compose -f docker/compose.yaml up -d --build
#   docker compose -f docker/compose.yaml up -d --scale worker=4      # more workers
#   SDP_URL=http://127.0.0.1:8000 sdp tasks                            # the CLI, from the host
#
# Every setting is an SDP_* variable (docs/scaling.md lists them). The API token and the passwords
# come from the environment, or from docker/.env (compose reads it from this file's folder):
#
#   cp docker/.env.example docker/.env     # then put your own secrets in it
#
# compose refuses to start while one of them is unset.

name: sdp

x-sdp-image: &sdp-image
  image: sdp-service:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      BASE_IMAGE: python:3.11-slim-bookworm
      TORCH_INDEX_URL: https://download.pytorch.org/whl/cpu

x-sdp-env: &sdp-env
  SDP_DATABASE_URL: postgresql://sdp:${SDP_POSTGRES_PASSWORD:?set SDP_POSTGRES_PASSWORD (see docker/.env.example)}@postgres:5432/sdp
  SDP_BROKER_URL: redis://:${SDP_REDIS_PASSWORD:?set SDP_REDIS_PASSWORD (see docker/.env.example)}@redis:6379/0
  SDP_DATA_DIR: /data
  # datasets go to this content-addressed blob store, which the API writes and every worker reads:
  # one named volume on one host; on several hosts, an NFS (or other shared) volume at the same path
  SDP_BLOB_DIR: /blobs

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: sdp
      POSTGRES_PASSWORD: ${SDP_POSTGRES_PASSWORD:?set SDP_POSTGRES_PASSWORD (see docker/.env.example)}
      POSTGRES_DB: sdp
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U sdp -d sdp"]
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  redis:
    image: redis:7
    # append-only: queued jobs survive a Redis restart; a password: the broker is not open to any
    # container on the network
    command: ["sh", "-c", 'exec redis-server --appendonly yes --requirepass "$$REDIS_PASSWORD"']
    environment:
      REDIS_PASSWORD: ${SDP_REDIS_PASSWORD:?set SDP_REDIS_PASSWORD (see docker/.env.example)}
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", 'REDISCLI_AUTH="$$REDIS_PASSWORD" redis-cli ping | grep -q PONG']
      interval: 5s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  migrate:
    <<: *sdp-image
    command: ["db", "upgrade"]
    environment:
      <<: *sdp-env
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  api:
    <<: *sdp-image
    command: ["serve", "--no-worker", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *sdp-env
      # `sdp serve --host 0.0.0.0` refuses to start without tokens
      SDP_API_TOKENS: ${SDP_API_TOKENS:?set SDP_API_TOKENS (see docker/.env.example)}
      SDP_PROTECT_ACT: ${SDP_PROTECT_ACT:-0}
      SDP_PROTECT_READS: ${SDP_PROTECT_READS:-0}
      SDP_POLICY_CACHE_SIZE: "16"
      SDP_BATCH_MAX_SIZE: "32"
      SDP_BATCH_MAX_WAIT_MS: "0"
    ports:
      - "8000:8000"
    volumes:
      - api-data:/data
      - blobs:/blobs
    depends_on:
      migrate:
        condition: service_completed_successfully
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=5)"
      interval: 15s
      timeout: 10s
      start_period: 60s
      retries: 3
    restart: unless-stopped

  worker:
    <<: *sdp-image
    command: ["worker", "--concurrency", "1"]
    environment:
      <<: *sdp-env
      SDP_EVAL_WORKERS: "2"
    volumes:
      - blobs:/blobs
    deploy:
      replicas: 2
    depends_on:
      migrate:
        condition: service_completed_successfully
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy
    healthcheck:
      # this container's worker answers a broker ping (node names end in @<container hostname>)
      test:
        - CMD-SHELL
        - celery -A workers.celery_app inspect ping --timeout 10 --json | grep -q "@$$(cat /etc/hostname)\""
      interval: 60s
      timeout: 45s
      start_period: 120s
      retries: 3
    # stopping is a warm shutdown: a running job may finish within this grace period; after it the
    # container is killed, and another worker's lost-job check (SDP_STALE_AFTER_S) queues the job
    # again (registration is idempotent by job id)
    stop_grace_period: 60s
    restart: unless-stopped

volumes:
  pg-data:
  redis-data:
  api-data:
  blobs:
