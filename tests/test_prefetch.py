"""``markerdepth.training.prefetch.prefetched`` (the training loops' batches made one step ahead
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


def test_the_patch_network_trained_beside_the_proposer_is_the_one_trained_here(tmp_path):
    """``PatchTraining`` (its own process, one thread, the scenes mapped from a file) returns the
    very network ``train_patch_net`` trains with one thread in this process, and its steps."""
    from dataclasses import replace

    import torch

    from helpers import default_template
    from markerdepth.data_gen.render import SceneConfig
    from markerdepth.training.detector_nets import (PatchTraining, ProposerOptions, proposer_scene_config,
                                                    render_scenes, train_patch_net)

    opt = replace(ProposerOptions(), patch_steps=6)
    cfg = proposer_scene_config(SceneConfig(image_size=(640, 480), hfov_deg=(62.0, 62.0)), (320, 240), 62.0, opt)
    store = tmp_path / "scenes.npy"
    stack = render_scenes(default_template(), 0.4, 0.3, cfg, 24, seed=5, workers=1, store=store)
    assert isinstance(stack.images, np.memmap) and stack.present.sum() >= 10
    job = PatchTraining(store, stack, opt, 6)
    steps = []
    try:
        model, hist = job.result(steps.append)
    finally:
        job.stop()
    assert sum(steps) == 6 and hist["steps"] == 6
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        here, _ = train_patch_net(stack, opt, steps=6)
    finally:
        torch.set_num_threads(threads)
    a, b = model.state_dict(), here.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    # a failure in the process is raised here, naming it
    from markerdepth.errors import TrainingError
    from markerdepth.training.detector_nets import SceneStack

    none = SceneStack(stack.images, stack.corners, np.zeros_like(stack.present), stack.min_side)
    job = PatchTraining(store, none, opt, 6)
    try:
        with pytest.raises(TrainingError, match="patch network.*need at least 10"):
            job.result()
    finally:
        job.stop()
