# One image for every role of docker-compose.yml: controller (`condt serve`), Ray head and Ray
# workers (`ray start`), and the MLflow server. The trial code (condt, worker) must be the same
# on the controller and on every Ray worker: Ray ships the actor by reference to `worker`.
#
#   docker build -t condt-lab .                                   # torch from PyPI (CUDA build)
#   docker build -t condt-lab --build-arg TORCH_INDEX_URL=<PyTorch's CPU wheel index> .
FROM python:3.11-slim

ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=
ENV PIP_NO_CACHE_DIR=1 \
    PYTHONUNBUFFERED=1 \
    CONDT_HOME=/data \
    MLFLOW_DISABLE_TELEMETRY=true \
    RAY_USAGE_STATS_ENABLED=0 \
    HF_HUB_OFFLINE=1

# git: runs record the code's commit; libgl/libglib: MuJoCo and OpenCV import cleanly headless;
# g++: the fused CPU kernels (condt/models/fast/cpu_kernels.cpp) compile on first use, for the CPU the
# container runs on (not at build time: -march=native would fit the build machine instead)
RUN apt-get update \
 && apt-get install -y --no-install-recommends git libgl1 libglib2.0-0 curl g++ \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
RUN if [ -n "$TORCH_INDEX_URL" ]; then \
      pip install "torch==${TORCH_VERSION}" --index-url "$TORCH_INDEX_URL"; \
    else pip install "torch==${TORCH_VERSION}"; fi
# every other package at the version of the lock that `make` installs (requirements.lock), compiled
# to bytecode here so that no container start compiles mlflow, Ray and the rest from source
RUN pip install "uv==0.13.15"
COPY pyproject.toml README.md requirements.lock ./
COPY condt ./condt
COPY service ./service
COPY worker ./worker
COPY dashboard ./dashboard
COPY lab ./lab
# gpu: nvidia-ml-py, for MLflow's GPU system metrics on the GPU workers (inert elsewhere)
RUN uv pip install --system --no-cache --compile-bytecode -c requirements.lock ".[postgres,atari,adroit,gpu]"

VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s \
  CMD curl -fsS http://127.0.0.1:8000/api/health || exit 1
CMD ["condt", "serve", "--host", "0.0.0.0", "--port", "8000"]
