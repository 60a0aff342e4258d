"""Worker pools that cannot respawn forever.

A ``multiprocessing.Pool`` whose initializer raises starts a new worker in its place, which
raises again, for ever: the parent waits on ``imap`` with no error (seen with a bad background
folder or detector file given to ``render_scenes`` / ``synthetic_detections`` directly). So the
pools' initializers run through :func:`run_guarded`, which keeps the exception in the worker's
state, and each task first calls :func:`raise_init_error`: the exception reaches the parent
through ``imap`` like any task's, and the pool is terminated.
"""
from __future__ import annotations


def run_guarded(state: dict, init, *args) -> None:
    """``init(*args)`` in a pool worker; its exception kept as ``state["init_error"]``, not raised."""
    state.pop("init_error", None)
    try:
        init(*args)
    except Exception as exc:  # noqa: BLE001 - handed to the parent by the worker's first task
        state["init_error"] = exc


def raise_init_error(state: dict) -> None:
    """Raise the exception :func:`run_guarded` kept, if any (the start of every task)."""
    exc = state.get("init_error")
    if exc is not None:
        raise exc
