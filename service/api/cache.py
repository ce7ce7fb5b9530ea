"""A short-lived cache of rendered sweep statuses, for the many clients that poll one sweep.

A sweep's status changes when the scheduler writes, which it does every `poll_interval_s`; a
dashboard tab polls about once a second. Two hundred pollers of one sweep therefore ask the same
question a few hundred times between two answers changing. The first request in a window renders
the JSON (one database read, one validation) while the others wait for it; all get those bytes,
already gzipped for the clients that accept it, and an ETag for conditional requests
(`service.api.status_feed`). Mutations through the API clear the cache once they have
committed, and a render that began before a clear is not stored, so a client never reads its
own change late.
"""

from __future__ import annotations

import asyncio
import gzip
import hashlib
import threading
import time
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Rendered:
    """One rendered status: the JSON, its gzip encoding and the tag both share."""

    body: bytes
    tag: str = field(init=False)  # hex digest of `body`: equal bodies, equal tags
    gzipped: bytes = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tag", hashlib.blake2b(self.body, digest_size=12).hexdigest())
        # level 5: 10-20 KB of JSON in about 0.1 ms, to a tenth of its size; done once per render
        object.__setattr__(self, "gzipped", gzip.compress(self.body, compresslevel=5, mtime=0))


class StatusCache:
    def __init__(self, ttl_s: float) -> None:
        self.ttl_s = ttl_s
        self._data: dict[int, tuple[float, Rendered]] = {}
        self._lock = threading.Lock()
        self._generation = 0  # bumped by every clear
        self._renders: dict[int, asyncio.Lock] = {}  # one render per key at a time (event loop only)

    def render_lock(self, key: int) -> asyncio.Lock:
        """Held while one request renders `key`: the others wait for its bytes, not render too."""
        return self._renders.setdefault(key, asyncio.Lock())

    @property
    def generation(self) -> int:
        """Read it before a render and hand it to `put`: a clear in between discards the render."""
        return self._generation

    def get(self, key: int) -> Rendered | None:
        if self.ttl_s <= 0:
            return None
        with self._lock:
            hit = self._data.get(key)
        if hit is None or time.monotonic() - hit[0] > self.ttl_s:
            return None
        return hit[1]

    def put(self, key: int, rendered: Rendered, generation: int | None = None) -> None:
        """Keep `rendered` for `ttl_s`, unless the cache was cleared since `generation`."""
        if self.ttl_s > 0:
            with self._lock:
                if generation is None or generation == self._generation:
                    self._data[key] = (time.monotonic(), rendered)

    def clear(self) -> None:
        with self._lock:
            self._generation += 1
            self._data.clear()
