# navloc for many machines: Postgres (the truth), Redis (the broker), MinIO (S3 blobs), one
# migrate step, the API, CPU workers and a GPU trainer. Scale workers with
#   docker compose up -d --scale worker=4
# Credentials below are for a local stack; override them in .env for anything shared.

x-navloc-env: &navloc-env
  NAVLOC_DATABASE_URL: postgresql+psycopg://navloc:navloc@postgres:5432/navloc
  NAVLOC_BROKER_URL: redis://redis:6379/0
  NAVLOC_STORAGE_URL: s3://navloc/blobs
  NAVLOC_S3_ENDPOINT_URL: http://minio:9000
  NAVLOC_S3_REGION: us-east-1
  # boto3 reads the standard AWS variables; MinIO's root user doubles as the access key here.
  AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-navloc}
  AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-navloc-secret}
  NAVLOC_DATA_DIR: /data

# Every navloc process needs the schema migrated, the broker up and the bucket made.
x-navloc-depends: &navloc-depends
  migrate:
    condition: service_completed_successfully
  redis:
    condition: service_healthy
  minio-init:
    condition: service_completed_successfully

x-worker-healthcheck: &worker-healthcheck
  # A worker is healthy when it answers a broadcast ping through the broker.
  test: ["CMD-SHELL", "celery -A app.worker:celery_app inspect ping -d celery@$$HOSTNAME --timeout 10"]
  interval: 30s
  timeout: 20s
  retries: 5
  start_period: 30s

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: navloc
      POSTGRES_PASSWORD: navloc
      POSTGRES_DB: navloc
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U navloc -d navloc"]
      interval: 5s
      timeout: 3s
      retries: 20

  redis:
    image: redis:7
    # Append-only file: queued messages survive a broker restart (the jobs table stays the truth).
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redisdata:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 20

  minio:
    image: minio/minio:latest
    command: ["server", "/data", "--console-address", ":9001"]
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-navloc}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-navloc-secret}
    volumes:
      - miniodata:/data
    ports:
      - "9001:9001"  # web console
    healthcheck:
      # The image ships mc but not curl.
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      timeout: 5s
      retries: 20

  # One-shot: the bucket must exist before anything starts (S3Storage checks it at startup).
  minio-init:
    image: minio/mc:latest
    depends_on:
      minio:
        condition: service_healthy
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-navloc}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-navloc-secret}
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        mc alias set local http://minio:9000 "$$MINIO_ROOT_USER" "$$MINIO_ROOT_PASSWORD" &&
        mc mb --ignore-existing local/navloc
    restart: "no"

  # One-shot: one process migrates, so the API and N workers never race on the schema.
  migrate:
    build: .
    command: ["navloc", "db", "upgrade"]
    environment: *navloc-env
    depends_on:
      postgres:
        condition: service_healthy
    restart: "no"

  api:
    build: .
    # Dedicated workers below, so the API does not start its embedded one.
    command: ["navloc", "serve", "--host", "0.0.0.0", "--port", "8000", "--no-with-worker"]
    environment: *navloc-env
    volumes:
      # Partial tus uploads live on the API's local disk; finished blobs go to MinIO.
      - navloc-data:/data
    ports:
      - "8000:8000"
    depends_on: *navloc-depends
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/v1/health')"]
      interval: 10s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  worker:
    build: .
    command: ["navloc", "worker", "--queues", "cpu"]
    environment: *navloc-env
    depends_on: *navloc-depends
    healthcheck: *worker-healthcheck
    # Let a running job reach its next step boundary before SIGKILL (the lease covers the rest).
    stop_grace_period: 60s
    restart: unless-stopped

  trainer:
    build: .
    # The image's torch must be a CUDA build for this service to use the GPU.
    command: ["navloc", "worker", "--queues", "gpu"]
    environment: *navloc-env
    depends_on: *navloc-depends
    healthcheck: *worker-healthcheck
    stop_grace_period: 60s
    restart: unless-stopped
    # DDP over several GPUs shares tensors through /dev/shm; Docker's 64 MB default is too small.
    shm_size: "8gb"
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

volumes:
  pgdata:
  redisdata:
  miniodata:
  navloc-data:
