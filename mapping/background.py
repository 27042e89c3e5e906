"""``InOrder``: work run on one background thread, strictly in submission order.

The LiDAR back end (keyframes, loop search and verification, the pose graph, the map's voxels and
views) never changes the front end (:mod:`flockmap.mapping.backend`), so the front end need not
wait for it: it hands each keyframe over and registers the next scan while the back end works
on the other core. One thread, first in first out, so the back end sees exactly the sequence it
would see inline and every result is the same bit for bit; only the wall time changes.

``submit`` blocks while ``max_pending`` tasks wait (memory stays bounded when the back end falls
behind); ``drain`` waits for everything and re-raises the first error a task raised, in the
caller's thread. With ``threaded=False`` tasks run at once in the caller (the same results).
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable


class InOrder:
    def __init__(self, threaded: bool = True, max_pending: int = 8, name: str = "flockmap-backend"):
        self._pool = ThreadPoolExecutor(1, thread_name_prefix=name) if threaded else None
        self._pending: deque[Future] = deque()
        self.max_pending = max(1, int(max_pending))
        self._error: BaseException | None = None  # the first task's error: later tasks are skipped

    def submit(self, fn: Callable[[], None]) -> None:
        """Run ``fn()`` after every task submitted before it (at once without a thread); raises
        the error of an earlier task that failed."""
        self._raise()
        if self._pool is None:
            fn()
            return
        while self._pending and (self._pending[0].done() or len(self._pending) >= self.max_pending):
            self._pending.popleft().result()
        self._raise()
        self._pending.append(self._pool.submit(self._run, fn))

    def _run(self, fn: Callable[[], None]) -> None:
        if self._error is None:
            try:
                fn()
            except BaseException as e:  # noqa: BLE001 - handed to the caller's thread by _raise
                self._error = e

    def _raise(self) -> None:
        if self._error is not None:
            raise self._error

    def drain(self) -> None:
        """Wait for every submitted task; re-raise the first error a task raised."""
        while self._pending:
            self._pending.popleft().result()
        self._raise()

    def close(self) -> None:
        """Drain, then stop the thread."""
        try:
            self.drain()
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
                self._pool = None
