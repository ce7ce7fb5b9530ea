"""The embedded Ray's start on a busy machine: Ray gives a new node a fixed 30 s to register and
then raises "timed out during startup"; the backend recognises that error and starts again."""

from __future__ import annotations

import inspect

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
