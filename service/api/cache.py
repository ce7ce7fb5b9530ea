"""A short-lived cache of rendered sweep statuses, for the many clients that poll one sweep.

A sweep's status changes when the scheduler writes, which it does every `poll_interval_s`; a
dashboard tab polls about once a second. Two hundred pollers of one sweep therefore ask the same
question a few hundred times between two answers changing. The first request in a window renders
the JSON (one database read, one validation) while the others wait for it; all get those bytes.
Mutations through the API clear it, so a client never reads its own change late.
"""

from __future__ import annotations

import asyncio
import threading
import time


class StatusCache:
    def __init__(self, ttl_s: float) -> None:
        self.ttl_s = ttl_s
        self._data: dict[int, tuple[float, bytes]] = {}
        self._lock = threading.Lock()
        self._renders: dict[int, asyncio.Lock] = {}  # one render per key at a time (event loop only)

    def render_lock(self, key: int) -> asyncio.Lock:
        """Held while one request renders `key`: the others wait for its bytes, not render too."""
        return self._renders.setdefault(key, asyncio.Lock())

    def get(self, key: int) -> bytes | None:
        if self.ttl_s <= 0:
            return None
        with self._lock:
            hit = self._data.get(key)
        if hit is None or time.monotonic() - hit[0] > self.ttl_s:
            return None
        return hit[1]

    def put(self, key: int, body: bytes) -> None:
        if self.ttl_s > 0:
            with self._lock:
                self._data[key] = (time.monotonic(), body)

    def clear(self) -> None:
        with self._lock:
            self._data.clear()
