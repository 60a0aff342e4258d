"""``markerdepth.training.prefetch.prefetched``: the training loops' batches made one step ahead
on a thread, exactly as the loop would make them itself."""
import threading
import time

import numpy as np
import pytest

from markerdepth.training.prefetch import prefetched


def _threads():
    return [t for t in threading.enumerate() if t.name == "markerdepth-batches"]


def test_the_same_batches_in_the_same_order_as_made_inline():
    """One generator drawn in order on the thread gives the very numbers the inline loop draws."""
    inline_rng, ahead_rng = np.random.default_rng(7), np.random.default_rng(7)
    inline = [inline_rng.normal(size=5) for _ in range(50)]
    ahead = list(prefetched(lambda k: ahead_rng.normal(size=5), 50, depth=3))
    assert len(ahead) == 50 and all(np.array_equal(a, b) for a, b in zip(inline, ahead))
    assert list(prefetched(lambda k: k, 0)) == []


def test_an_error_making_a_batch_is_raised_at_that_batch():
    def make(k):
        if k == 3:
            raise ValueError(f"batch {k} is broken")
        return k

    got = []
    with pytest.raises(ValueError, match="batch 3 is broken"):
        for v in prefetched(make, 10):
            got.append(v)
    assert got == [0, 1, 2]
    time.sleep(0.05)
    assert not _threads()


def test_a_consumer_that_stops_early_stops_the_thread():
    made = []

    def make(k):
        made.append(k)
        return k

    for v in prefetched(make, 1000, depth=2):
        if v == 4:
            break
    deadline = time.time() + 2.0
    while _threads() and time.time() < deadline:
        time.sleep(0.01)
    assert not _threads()
    assert len(made) <= 5 + 2 + 1  # at most depth (and the one being made) ahead of the consumer


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="n -1"):
        list(prefetched(lambda k: k, -1))
    with pytest.raises(ValueError, match="depth 0"):
        list(prefetched(lambda k: k, 3, depth=0))
