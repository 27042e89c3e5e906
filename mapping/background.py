"""Work run off the front end's path, on one background thread, strictly in submission order.

The LiDAR map keyframes' work (:class:`flockmap.mapping.keyframe_map.KeyframeMap`: the back end's
loop search and graph, the voxel map, the views) never changes the front end, so the front end need
not wait for it: it hands each keyframe over and registers the next scan while the thread takes it.
One thread, first in first out, so the work sees exactly the sequence it would see inline and every
result is the same bit for bit; only the wall time changes.

``InOrder`` runs callables: ``submit`` blocks while ``max_pending`` tasks wait (memory stays bounded
when the thread falls behind); ``drain`` waits for everything and re-raises the first error a task
raised, in the caller's thread. With ``threaded=False`` tasks run at once in the caller (the same
results). ``Worker`` is method calls on one object over an ``InOrder``.

Measured and dropped: the work in a worker process (a fork server; the object pickles whole,
gtsam graph included). It has its own interpreter lock, but it was slower: the motion-distorted
150 m world took 29.7 s against the thread's 25.0 s (medians of 3, alternating; 30.9 s at nice 19),
the 100 m world about the same (12.8-15.7 s against 11.8-15.9 s). The worker's full core starves
small_gicp's two OpenMP threads in the front end, whose every parallel region waits for its
slowest thread; the thread, held back by the lock, leaves them the cores.
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable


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


class Worker:
    """Method calls on one object, in order, on an ``InOrder`` (a thread, or inline):
    ``call(method, *args)`` queues a call, ``ask(method, *args)`` waits for every earlier call and
    returns the method's result, ``close()`` waits and returns the object; an error a call raised
    comes back from the next of these (inline: from the call itself)."""

    def __init__(self, obj: Any, threaded: bool = True, max_pending: int = 8):
        self.obj = obj
        self._work = InOrder(threaded, max_pending)

    def call(self, method: str, *args) -> None:
        self._work.submit(lambda: getattr(self.obj, method)(*args))

    def ask(self, method: str, *args):
        self._work.drain()
        return getattr(self.obj, method)(*args)

    def close(self):
        self._work.close()
        return self.obj
