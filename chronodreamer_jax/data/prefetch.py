"""Items made ahead in a background thread, handed out in order: the trainers' data prefetch.

Both trainers' batches are pure functions of their number (``WindowLoader.make_batch(k)``,
``FrameData.batch_uint8(step)``), so one thread that makes ``k, k + 1, ...`` a few ahead of the
consumer overlaps NumPy's work with the accelerator's without changing what the consumer sees.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
from typing import Any, Callable, Iterator


def prefetched(make: Callable[[int], Any], start: int, stop: int | None = None, *, depth: int = 2,
               what: str = "an item", name: str = "prefetch") -> Iterator[tuple[int, Any, float]]:
    """Yields ``(k, make(k), wait_s)`` for ``k = start, start + 1, ...`` up to ``stop - 1`` (without
    end for ``stop=None``), in order; ``wait_s`` is the time the consumer waited for that item.

    With ``depth > 0`` a daemon thread (called ``name``) makes up to ``depth`` items ahead; with
    ``depth <= 0`` each is made in line. A failure in ``make`` is raised in the consumer (either way) as
    ``RuntimeError("preparing <what> failed (item k)")`` from the original error, instead of leaving
    the consumer waiting. Closing the generator (``close()``, or leaving a ``for`` loop over it and
    dropping it) stops the thread.
    """
    def ks():  # a fresh sequence for each of the two loops below
        return range(start, stop) if stop is not None else itertools.count(start)

    if depth <= 0:
        for k in ks():
            t = time.perf_counter()
            try:
                item = make(k)
            except Exception as exc:
                raise RuntimeError(f"preparing {what} failed (item {k})") from exc
            yield k, item, time.perf_counter() - t
        return
    ready: queue.Queue = queue.Queue(maxsize=depth)
    stop_event = threading.Event()

    def hand_over(entry) -> bool:  # False once the consumer has gone
        while not stop_event.is_set():
            try:
                ready.put(entry, timeout=0.1)
                return True
            except queue.Full:
                pass
        return False

    def produce():
        k = start
        try:
            for k in ks():
                if not hand_over((k, make(k), None)):
                    return
        except BaseException as exc:  # handed to the consumer, which raises it
            hand_over((k, None, exc))

    thread = threading.Thread(target=produce, name=name, daemon=True)
    thread.start()
    try:
        for _ in ks():
            t = time.perf_counter()
            k, item, error = ready.get()
            if error is not None:
                raise RuntimeError(f"preparing {what} failed (item {k})") from error
            yield k, item, time.perf_counter() - t
    finally:
        stop_event.set()
        thread.join(timeout=5)

