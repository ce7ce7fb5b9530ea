"""docker-compose.yml is a valid compose file with every role (Debian's docker-compose validates
it; there is no engine here)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SECRETS = {"CONDT_API_TOKEN": "t", "POSTGRES_PASSWORD": "p", "RAY_AUTH_TOKEN": "r"}

pytestmark = pytest.mark.skipif(shutil.which("docker-compose") is None,
                                reason="needs Debian's docker-compose: apt-get install docker-compose")


def _compose(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k not in SECRETS}
    return subprocess.run(["docker-compose", "-f", str(ROOT / "docker-compose.yml"), *args],
                          capture_output=True, text=True, env={**base, **(env or {})}, cwd=ROOT,
                          timeout=60)


def test_the_compose_file_is_valid():
    out = _compose("config", "-q", env=SECRETS)
    assert out.returncode == 0, out.stderr


def test_it_has_every_role_and_a_gpu_profile():
    import yaml

    services = yaml.safe_load(_compose("config", env=SECRETS).stdout)["services"]
    assert set(services) == {"postgres", "mlflow", "ray-head", "ray-worker", "ray-worker-gpu",
                             "controller"}
    assert services["ray-worker-gpu"]["profiles"] == ["gpu"]
    assert "--num-gpus=1" in services["ray-worker-gpu"]["command"]


def test_it_refuses_to_start_without_its_secrets():
    out = _compose("config", "-q")
    assert out.returncode != 0 and "set POSTGRES_PASSWORD" in out.stderr


def test_the_controller_uses_postgres_the_mlflow_server_and_the_ray_head():
    import yaml

    config = yaml.safe_load(_compose("config", env=SECRETS).stdout)
    env = config["services"]["controller"]["environment"]
    assert env["CONDT_DATABASE_URL"].startswith("postgresql+psycopg://")
    assert env["MLFLOW_TRACKING_URI"] == "http://mlflow:5000" and env["RAY_ADDRESS"] == "ray-head:6379"
    assert env["CONDT_API_TOKEN"] == "t"
    mlflow = config["services"]["mlflow"]
    assert mlflow["environment"]["MLFLOW_SERVER_ENABLE_JOB_EXECUTION"] == "false"
    assert "--workers 1" in mlflow["command"] and "postgresql+psycopg://" in mlflow["command"]
    raw = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"]
    published = [p for s in raw.values() for p in s.get("ports", [])]
    assert published and all(p.startswith("127.0.0.1:") for p in published)  # loopback only


def test_the_controller_starts_once_the_mlflow_server_answers_its_health_check():
    import yaml

    services = yaml.safe_load(_compose("config", env=SECRETS).stdout)["services"]
    check = services["mlflow"]["healthcheck"]
    assert check["test"][-1] == "http://127.0.0.1:5000/health"  # MLflow's own, not the image's
    assert services["controller"]["depends_on"]["mlflow"] == {"condition": "service_healthy"}
    for role in ("ray-head", "ray-worker", "controller"):  # a trial reserving no GPU sees none
        assert services[role]["environment"]["RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO"] == "1"


def test_the_image_installs_the_gpu_extra_for_the_gpu_metrics():
    assert '".[postgres,atari,adroit,gpu]"' in (ROOT / "Dockerfile").read_text()
