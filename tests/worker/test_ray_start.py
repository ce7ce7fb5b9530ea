"""The embedded Ray's start on a busy machine: Ray gives a new node a fixed 30 s to register and
then raises "timed out during startup"; the backend recognises that error and starts again."""

from __future__ import annotations

import inspect
import time

from worker.ray_backend import EMBEDDED_START_TRIES, is_start_timeout


def test_the_timeout_the_backend_retries_is_the_one_this_ray_raises():
    from ray._private import node

    source = inspect.getsource(node.Node.__init__)
    assert "raylet_start_wait_time_s = 30" in source  # the fixed wait the retries make up for
    start = source.rindex("raise Exception(", 0, source.index("timed out during startup"))
    message = source[start:source.index(")", start)]
    text = "".join(part.strip().strip('"') for part in message.split("\n")[1:])
    assert is_start_timeout(Exception(text)), text
    assert not is_start_timeout(PermissionError("[Errno 13] Permission denied: '/tmp/ray'"))
    assert EMBEDDED_START_TRIES >= 2


def test_what_a_failed_start_left_running_is_killed_and_nothing_older():
    """A half-started node leaves its GCS and raylet running under the driver: the backend kills
    the descendants that appeared during the attempt, and only those."""
    import subprocess
    import sys

    from worker.ray_backend import _kill_new_descendants, descendants

    older = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        before = descendants()
        assert older.pid in before
        newer = subprocess.Popen(["bash", "-c", "sleep 60 & wait"])  # a child with a child
        deadline = time.monotonic() + 10
        while len(descendants() - before) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert {newer.pid} < descendants() - before
        assert _kill_new_descendants(before) == 2
        assert newer.wait(10) == -9
        assert older.poll() is None  # there before the attempt: left alone
    finally:
        older.kill()
        older.wait()
