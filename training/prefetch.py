"""Batches made on a background thread while the network trains on the previous one.

The training loops' batches (crops, patches, photometric jitter, targets) are NumPy and OpenCV
work that holds the GIL only in part; PyTorch releases it inside its operators. Made one step
ahead on one thread, in order, from the same random generator, they are exactly the batches the
loop would have made itself: the training's result does not change, only its time.
"""
from __future__ import annotations

import queue
import threading
from typing import Callable, Iterator, TypeVar

T = TypeVar("T")

_DONE = object()


def prefetched(make: Callable[[int], T], n: int, depth: int = 2) -> Iterator[T]:
    """``make(0), make(1), ... make(n - 1)``, each made on one background thread up to ``depth``
    batches ahead of the consumer. An exception in ``make`` is raised in the consumer at that
    batch; a consumer that stops early (an exception, an interrupt, ``break``) stops the thread
    after the batch it is making."""
    if n < 0 or depth < 1:
        raise ValueError(f"prefetched: n {n} must be >= 0 and depth {depth} >= 1")
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def produce():
        try:
            for i in range(n):
                if stop.is_set():
                    return
                item = make(i)
                while not stop.is_set():
                    try:
                        q.put((True, item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
        except BaseException as e:  # handed to the consumer, raised there
            q.put((False, e))
            return
        q.put((True, _DONE))

    worker = threading.Thread(target=produce, name="markerdepth-batches", daemon=True)
    worker.start()
    try:
        while True:
            ok, item = q.get()
            if not ok:
                raise item
            if item is _DONE:
                return
            yield item
    finally:
        stop.set()
        while worker.is_alive():  # unblock a producer waiting on a full queue
            try:
                q.get_nowait()
            except queue.Empty:
                pass
            worker.join(timeout=0.05)
