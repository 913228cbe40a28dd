# dm4d on one machine: Redis (AOF, noeviction), the API, a CPU worker and the reaper,
# sharing the artifact volume. From the repository root:
#   DM4D_API_KEYS="alice:$(openssl rand -hex 24)" docker compose -f docker/compose.yaml up --build
# GPU worker beside the CPU one (paper-preset GPU stages go to it; the CPU worker then
# takes only CPU stages):
#   DM4D_CPU_WORKER_SERVES=cpu docker compose -f docker/compose.yaml --profile gpu up --build
# Artifacts in S3-compatible storage (MinIO here) instead of the shared volume: each
# process then keeps only a scratch cache in its own /data (docs/service.md, "three hosts"):
#   DM4D_ARTIFACT_STORE=s3://dm4d DM4D_S3_ENDPOINT_URL=http://minio:9000 \
#   AWS_ACCESS_KEY_ID=dm4d AWS_SECRET_ACCESS_KEY="$(openssl rand -hex 24)" \
#   docker compose -f docker/compose.yaml --profile s3 up --build
name: dm4d

x-dm4d-env: &dm4d-env
  REDIS_URL: redis://redis:6379/0
  DM4D_DATA_DIR: /data
  DM4D_MODE: production
  # unset: the artifact volume below; s3://bucket/prefix: object storage
  DM4D_ARTIFACT_STORE: ${DM4D_ARTIFACT_STORE:-}
  DM4D_S3_ENDPOINT_URL: ${DM4D_S3_ENDPOINT_URL:-}
  AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID:-}
  AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY:-}
  AWS_DEFAULT_REGION: ${AWS_DEFAULT_REGION:-us-east-1}

services:
  redis:
    image: redis:7.2-alpine
    command:
      - redis-server
      - --appendonly
      - "yes"
      - --appendfsync
      - everysec
      - --maxmemory-policy
      - noeviction
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile.api
    command: ["dm4d", "api", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      <<: *dm4d-env
      DM4D_API_KEYS: ${DM4D_API_KEYS:?set DM4D_API_KEYS, e.g. alice:<long random secret>}
    ports:
      - "8000:8000"
    volumes:
      - artifacts:/data
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  worker:
    build:
      context: ..
      dockerfile: docker/Dockerfile.worker
    command: ["dm4d", "worker"]
    environment:
      <<: *dm4d-env
      # alone it runs every stage; beside worker-cuda set DM4D_CPU_WORKER_SERVES=cpu
      DM4D_SERVES: ${DM4D_CPU_WORKER_SERVES:-gpu,cpu}
    volumes:
      - artifacts:/data
    depends_on:
      redis:
        condition: service_healthy
    # SIGTERM makes the running stage checkpoint and requeue; give it time to.
    stop_grace_period: 2m
    restart: unless-stopped

  reaper:
    build:
      context: ..
      dockerfile: docker/Dockerfile.worker
    command: ["dm4d", "worker", "--reaper"]
    environment:
      <<: *dm4d-env
    volumes:
      - artifacts:/data
    depends_on:
      redis:
        condition: service_healthy
    restart: unless-stopped

  worker-cuda:
    profiles: ["gpu"]
    build:
      context: ..
      dockerfile: docker/Dockerfile.worker-cuda
    command: ["dm4d", "worker"]
    environment:
      <<: *dm4d-env
      # the gpu queue first; CPU stages too while it would otherwise idle
      DM4D_SERVES: ${DM4D_GPU_WORKER_SERVES:-gpu,cpu}
    volumes:
      - artifacts:/data
    depends_on:
      redis:
        condition: service_healthy
    stop_grace_period: 2m
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    restart: unless-stopped

  # S3-compatible object storage for the artifacts (profile s3). The credentials are the
  # AWS_* variables every dm4d service gets; minio-init makes the bucket once.
  minio:
    profiles: ["s3"]
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      # (no ":?" checks: compose reads them even when the s3 profile is off)
      MINIO_ROOT_USER: ${AWS_ACCESS_KEY_ID:-}
      MINIO_ROOT_PASSWORD: ${AWS_SECRET_ACCESS_KEY:-}
    ports:
      - "9000:9000"
      - "9001:9001"
    volumes:
      - minio-data:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  minio-init:
    profiles: ["s3"]
    image: minio/mc:RELEASE.2025-04-16T18-13-26Z
    depends_on:
      minio:
        condition: service_healthy
    environment:
      AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID:-}
      AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY:-}
      DM4D_ARTIFACT_STORE: ${DM4D_ARTIFACT_STORE:-s3://dm4d}
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        bucket=$${DM4D_ARTIFACT_STORE#s3://}; bucket=$${bucket%%/*};
        mc alias set local http://minio:9000 "$$AWS_ACCESS_KEY_ID" "$$AWS_SECRET_ACCESS_KEY"
        && mc mb --ignore-existing "local/$$bucket"
    restart: "no"

volumes:
  redis-data:
  artifacts:
  minio-data:
