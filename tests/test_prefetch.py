"""``data.prefetch.prefetched``: the trainers' shared background prefetch."""

import threading
import time

import numpy as np
import pytest

from chronodreamer_jax.data.prefetch import prefetched
from chronodreamer_jax.data.windows import LoaderConfig, WindowLoader, synthetic_streams


def _alive(name):
    return any(t.name == name and t.is_alive() for t in threading.enumerate())


def test_items_come_in_order_the_same_ahead_as_in_line():
    make = lambda k: np.full(3, k * k)  # noqa: E731
    for depth in (0, 1, 3):
        got = list(prefetched(make, 2, 9, depth=depth, name=f"test-order-{depth}"))
        assert [k for k, _, _ in got] == list(range(2, 9))
        for k, item, wait_s in got:
            np.testing.assert_array_equal(item, make(k))
            assert wait_s >= 0.0
        assert not _alive(f"test-order-{depth}")


def test_the_thread_stays_ahead_by_depth_and_stops_when_closed():
    made = []

    def make(k):
        made.append(k)
        return k

    gen = prefetched(make, 0, None, depth=2, name="test-unbounded")  # no end
    assert next(gen)[0] == 0
    deadline = time.time() + 10
    while len(made) < 4 and time.time() < deadline:
        time.sleep(0.01)
    time.sleep(0.2)
    # One handed out, two waiting in the queue, one made and held until there is room: no more.
    assert made == [0, 1, 2, 3]
    assert [next(gen)[0] for _ in range(3)] == [1, 2, 3]
    gen.close()
    assert not _alive("test-unbounded")


def test_a_failure_is_raised_in_the_consumer_naming_the_item_and_its_cause():
    def make(k):
        if k == 3:
            raise OSError("archive went away")
        return k

    for depth in (0, 2):
        got = []
        with pytest.raises(RuntimeError) as info:
            for k, _, _ in prefetched(make, 0, 10, depth=depth, what="a test batch", name="test-fail"):
                got.append(k)
        assert got == [0, 1, 2]
        assert isinstance(info.value.__cause__, OSError)
        assert str(info.value) == "preparing a test batch failed (item 3)"
        assert not _alive("test-fail")


def test_window_loader_raises_a_batch_that_fails_to_build_instead_of_waiting():
    streams = synthetic_streams(2, episodes=4, frames=10, tokens_per_frame=4, vocab_size=50, seed=1)
    loader = WindowLoader(streams, LoaderConfig(batch_size=4, num_frames=4, history_frames=2, seed=3, prefetch=2))
    build = loader.make_batch

    def make_batch(k):
        if k == 2:
            raise ValueError("bad window")
        return build(k)

    loader.make_batch = make_batch
    next(loader), next(loader)
    with pytest.raises(RuntimeError, match="preparing a training batch failed") as info:
        next(loader)
    assert isinstance(info.value.__cause__, ValueError)
    loader.close()
    assert not _alive("window-batches")
