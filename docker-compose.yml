# ConDT Lab on a small cluster: PostgreSQL, an MLflow server, a Ray head, scalable Ray workers
# (CPU; GPU workers with the `gpu` profile) and the controller (API + dashboard + scheduler).
# docs/cluster.md explains it. Secrets come from the environment or a .env file:
#
#   CONDT_API_TOKEN=... POSTGRES_PASSWORD=... RAY_AUTH_TOKEN=... docker-compose up -d --scale ray-worker=4
#   docker-compose --profile gpu up -d                       # adds ray-worker-gpu (NVIDIA runtime)
#
# Only the controller (8000), MLflow's UI (5000) and Ray's dashboard (8265) are published, on the
# host's loopback; the rest talk on the compose network.

x-image: &image
  image: condt-lab:latest
  build:
    context: .
    dockerfile: Dockerfile

x-env: &env
  CONDT_HOME: /data
  MLFLOW_TRACKING_URI: http://mlflow:5000
  RAY_AUTH_MODE: token
  RAY_AUTH_TOKEN: "${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN, a shared secret for the Ray cluster}"
  RAY_USAGE_STATS_ENABLED: "0"
  MLFLOW_DISABLE_TELEMETRY: "true"
  # a trial that reserves no GPU is shown none (CUDA_VISIBLE_DEVICES=""), whatever Ray's default;
  # every trial's actor sets it too (worker/ray_backend.py)
  RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO: "1"

x-ray-node: &ray-node
  <<: *image
  environment:
    <<: *env
  volumes:
    - condt-data:/data  # datasets, checkpoints and artifacts: the same path on every node
  shm_size: "2gb"  # Ray's object store lives in /dev/shm
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: condt
      POSTGRES_PASSWORD: "${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD}"
      POSTGRES_DB: condt
    volumes:
      - pg-data:/var/lib/postgresql/data
      - ./deploy/postgres-init.sql:/docker-entrypoint-initdb.d/10-mlflow.sql:ro
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U condt -d condt"]
      interval: 5s
      timeout: 5s
      retries: 20
    restart: unless-stopped

  mlflow:
    <<: *image
    # one worker and no job runner: 2 processes, ~0.5 GB (the defaults start 16, ~2.6 GB)
    command: >-
      mlflow server
      --backend-store-uri postgresql+psycopg://condt:${POSTGRES_PASSWORD}@postgres:5432/mlflow
      --artifacts-destination /data/mlartifacts --serve-artifacts
      --host 0.0.0.0 --port 5000 --workers 1
      --allowed-hosts mlflow,mlflow:5000,localhost,localhost:5000,127.0.0.1,127.0.0.1:5000
    environment:
      MLFLOW_SERVER_ENABLE_JOB_EXECUTION: "false"
      MLFLOW_DISABLE_TELEMETRY: "true"
    volumes:
      - condt-data:/data
    ports:
      - "127.0.0.1:5000:5000"
    # up once it answers: its store migrated and its routes served (the controller waits for it)
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:5000/health"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 60s
    depends_on:
      postgres:
        condition: service_healthy
    restart: unless-stopped

  ray-head:
    <<: *ray-node
    # --num-cpus=0: the head schedules, the workers train
    command: >-
      ray start --head --port=6379 --num-cpus=${RAY_HEAD_CPUS:-0}
      --dashboard-host=0.0.0.0 --disable-usage-stats --block
    ports:
      - "127.0.0.1:8265:8265"

  ray-worker:
    <<: *ray-node
    command: ray start --address=ray-head:6379 --disable-usage-stats --block
    depends_on:
      - ray-head

  ray-worker-gpu:
    <<: *ray-node
    profiles: ["gpu"]
    command: ray start --address=ray-head:6379 --num-gpus=1 --disable-usage-stats --block
    depends_on:
      - ray-head
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  controller:
    <<: *image
    command: condt serve --host 0.0.0.0 --port 8000
    environment:
      <<: *env
      RAY_ADDRESS: ray-head:6379
      CONDT_DATABASE_URL: postgresql+psycopg://condt:${POSTGRES_PASSWORD}@postgres:5432/condt
      CONDT_API_TOKEN: "${CONDT_API_TOKEN:?set CONDT_API_TOKEN - the controller listens beyond loopback}"
      CONDT_MLFLOW_UI_URL: http://127.0.0.1:5000
    volumes:
      - condt-data:/data
    ports:
      - "127.0.0.1:8000:8000"
    depends_on:
      postgres:
        condition: service_healthy
      mlflow:
        condition: service_healthy
      ray-head:
        condition: service_started
    restart: unless-stopped

volumes:
  condt-data:
  pg-data:
