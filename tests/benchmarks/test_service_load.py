"""`benchmarks/service_load.py`'s load generator against the real app over real HTTP: it keeps
its connection, decodes gzip, sends its last ETag back when asked to and counts the 304s."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest
import service_load
from service_testing import settings_env


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """The app (no scheduler) under uvicorn on a loopback port, with one sweep."""
    import uvicorn

    from service import search
    from service.app import create_app

    db = tmp_path_factory.mktemp("load") / "service.db"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with settings_env(CONDT_DATABASE_URL=f"sqlite:///{db}", CONDT_SCHEDULER="0"):
        server = uvicorn.Server(uvicorn.Config(create_app(scheduler=False), host="127.0.0.1",
                                               port=port, log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while not server.started:
            assert time.monotonic() < deadline and thread.is_alive(), "uvicorn did not start"
            time.sleep(0.05)
        # the app's start-up imports Ray Tune in a thread; wait for it here, or it goes on
        # importing while the next test modules run (they iterate sys.modules meanwhile)
        search.import_tune()
        # its dataset is not on this machine: the runs fail at submission, the sweep stays put
        sweep = service_load._get(f"{url}/api/sweeps", {"variants": ["dt", "condt"],
                                                        "datasets": ["hopper-medium"], "seeds": [0]})
        yield f"{url}/api/sweeps/{sweep['id']}"
        server.should_exit = True
        thread.join(30)


def test_clients_that_revalidate_get_304s_and_the_others_the_body(served):
    etag = asyncio.run(service_load._load(served, clients=3, seconds=1.5, interval=0.1, revalidate=True))
    plain = asyncio.run(service_load._load(served, clients=3, seconds=1.5, interval=0.1, revalidate=False))
    assert not etag["errors"] and not plain["errors"]
    assert etag["codes"].get(304, 0) > 3 * etag["codes"].get(200, 0) > 0  # one 200 per client, then 304s
    assert set(plain["codes"]) == {200} and plain["codes"][200] >= 15
    assert len(etag["latencies"]) == sum(etag["codes"].values())
    assert 0 <= etag["generator_cpu"] < 1.5


def test_one_connection_decodes_gzip_and_remembers_the_tag(served):
    async def two_gets():
        conn = service_load.Http11(served, revalidate=True)
        try:
            first = await conn.get()
            tag = conn.tag
            writer = conn.writer
            second = await conn.get()
            return first, second, tag, writer is conn.writer
        finally:
            conn.close()

    first, second, tag, same_connection = asyncio.run(two_gets())
    assert (first, second) == (200, 304) and tag.endswith(b'-gzip"') and same_connection


def test_a_missing_sweep_counts_as_an_error(served):
    missing = served.rsplit("/", 1)[0] + "/999999"
    result = asyncio.run(service_load._load(missing, clients=1, seconds=0.3, interval=0.1, revalidate=True))
    assert result["errors"].get("HTTP 404", 0) >= 1 and not result["latencies"]
