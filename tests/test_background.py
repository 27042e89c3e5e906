"""The map's keyframes on a background thread (``map.background``): the same results as inline,
tasks strictly in order, errors back in the caller's thread, a bounded queue."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

import flockmap
from flockmap.datasets.registry import open_dataset
from flockmap.mapping.background import InOrder, Worker
from flockmap.pipeline import run_dataset
from flockmap.simulator import simulate


def test_tasks_run_in_order_on_one_other_thread():
    done, threads = [], set()
    work = InOrder(max_pending=3)

    def task(i):
        time.sleep(0.02 if i == 0 else 0.0)  # the first is the slowest: order must still hold
        threads.add(threading.get_ident())
        done.append(i)

    for i in range(10):
        work.submit(lambda i=i: task(i))
        assert len(work._pending) <= 3  # the queue is bounded
    work.drain()
    assert done == list(range(10))
    assert threads and threading.get_ident() not in threads and len(threads) == 1
    inline = InOrder(threaded=False)
    inline.submit(lambda: threads.add(threading.get_ident()))
    assert threading.get_ident() in threads


def test_an_error_reaches_the_caller_and_the_later_tasks_do_not_run():
    done = []
    work = InOrder()
    work.submit(lambda: done.append(1))
    work.submit(lambda: 1 / 0)
    work.submit(lambda: done.append(3))  # after the failure: skipped
    with pytest.raises(ZeroDivisionError):
        work.drain()
    assert done == [1]
    with pytest.raises(ZeroDivisionError):
        work.submit(lambda: done.append(4))
    with pytest.raises(ZeroDivisionError):
        work.close()
    assert done == [1]


@pytest.mark.parametrize("threaded", [True, False], ids=["thread", "inline"])
def test_a_worker_asks_after_every_earlier_call_and_hands_its_object_back(threaded):
    class Log:
        def __init__(self):
            self.items = []

        def add(self, i):
            time.sleep(0.01 if i == 0 else 0.0)
            self.items.append(i)

        def count(self):
            return len(self.items)

        def fail(self):
            raise ValueError("bad keyframe")

    work = Worker(Log(), threaded=threaded, max_pending=2)
    for i in range(5):
        work.call("add", i)
    assert work.ask("count") == 5  # waited for the slow first call and the rest
    if not threaded:  # inline, the call itself raises
        with pytest.raises(ValueError, match="bad keyframe"):
            work.call("fail")
        return
    work.call("fail")
    work.call("add", 5)  # after the failure: skipped
    with pytest.raises(ValueError, match="bad keyframe"):
        work.ask("count")
    with pytest.raises(ValueError):
        work.close()
    assert work.obj.items == [0, 1, 2, 3, 4]


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "sim50"
    simulate(flockmap.load_config().simulator, out, max_frames=150, progress=False)
    return out


@pytest.mark.parametrize("backend", [True, False], ids=["backend", "no-backend"])
def test_background_and_inline_give_the_same_run(sim_dir, backend):
    """The back end never feeds the front end, and its one thread takes the keyframes in order:
    trajectory, map and counts are the same with the thread and without, to rounding (two inline
    runs already differ by 1e-14 m: small_gicp's sums over two threads are not in a fixed order)."""
    runs = []
    for background in (True, False):
        cfg = flockmap.load_config(overrides={"map": {"background": background}, "backend": {"enabled": backend}})
        res = run_dataset(open_dataset(sim_dir, cfg.dataset), cfg, progress=False)
        runs.append(res)
    a, b = runs
    np.testing.assert_allclose(a.trajectory.poses, b.trajectory.poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.voxel_map.points, b.voxel_map.points, rtol=0, atol=1e-9)
    sa, sb = dataclasses.asdict(a.stats), dataclasses.asdict(b.stats)
    np.testing.assert_allclose(sa.pop("nis"), sb.pop("nis"), rtol=1e-6)
    assert sa == sb
    assert len(a.voxel_map.points) > 10_000
    if backend:
        assert len(a.backend.keyframes) == len(b.backend.keyframes) > 10
