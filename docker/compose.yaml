# dm4d on one machine: Redis (AOF, noeviction), the API, a CPU worker and the reaper,
# sharing the artifact volume. From the repository root:
#   DM4D_API_KEYS="alice:$(openssl rand -hex 24)" docker compose -f docker/compose.yaml up --build
# GPU worker instead of (or beside) the CPU one:
#   docker compose -f docker/compose.yaml --profile gpu up --build worker-cuda
name: dm4d

x-dm4d-env: &dm4d-env
  REDIS_URL: redis://redis:6379/0
  DM4D_DATA_DIR: /data
  DM4D_MODE: production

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

volumes:
  redis-data:
  artifacts:
