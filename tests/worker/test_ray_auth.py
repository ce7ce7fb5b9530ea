"""The embedded Ray starts whatever the process did with `ray` before, on Ray's own auth default.

Ray fixes a process's auth mode when `ray` is first imported (2.61) and, since 2.59, turns token
auth on for a local `ray.init()`. Anything that changes RAY_AUTH_MODE after the import splits the
client from the cluster it starts. Each case runs in a fresh interpreter, since the test session's
own Ray is already up.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import json, os, sys
    import ray  # first, as a host program (or a test, or an import chain) may do
    before = os.environ.get("RAY_AUTH_MODE")
    from worker.ray_backend import RayBackend
    backend = RayBackend(num_cpus=1)
    backend.connect()

    @ray.remote
    def answer():  # runs in a worker process the embedded cluster started: it authenticates too
        return 42

    result = ray.get(answer.remote(), timeout=60)
    info = backend.describe()
    backend.shutdown()
    print(json.dumps({"result": result, "connected": info["connected"],
                      "auth_mode_unchanged": os.environ.get("RAY_AUTH_MODE") == before}))
""")


@pytest.mark.slow(reason="starts a Ray cluster of its own in a fresh interpreter, once per auth mode")
@pytest.mark.parametrize("auth_mode", [None, "token"], ids=["ray-default", "token-set-by-user"])
def test_the_embedded_backend_starts_when_ray_was_imported_before_it(auth_mode, tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_AUTH_MODE")}
    if auth_mode:
        env["RAY_AUTH_MODE"] = auth_mode
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True,
                          timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out == {"result": 42, "connected": True, "auth_mode_unchanged": True}
