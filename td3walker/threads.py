"""How many threads JAX's CPU backend computes with (``training.learner_threads``).

JAX sizes its CPU thread pool from the cores the process may run on when its backend
starts, and offers no other control (jax-ml/jax#1539). So the backend is started with the
process pinned to ``n`` of its cores, and the pinning is undone right away: the pool keeps
``n`` threads, while the env and the evaluations still run on every core. A small update
(width 120) is not worth sharing between threads, and the env keeps the other core
(measured: docs/tried.md).
"""

from __future__ import annotations

import os
import warnings

import jax

SETTING = "training.learner_threads"
_started_with: int | None = None  # the thread count this module started the backend with


def backend_started() -> bool:
    from jax._src import xla_bridge  # no public way to ask; absent: assume started, so nothing is changed

    return getattr(xla_bridge, "backends_are_initialized", lambda: True)()


def start_backend(threads: int) -> None:
    """Start JAX's CPU backend with ``threads`` compute threads (0: JAX's own choice, one per
    core). Warns, and changes nothing, when the backend is already running in this process
    (unless started here with as many threads, e.g. by an earlier run)."""
    global _started_with
    if threads <= 0 or threads == _started_with:
        return
    if not hasattr(os, "sched_setaffinity"):
        warnings.warn(f"{SETTING} = {threads} has no effect on this system (no CPU affinity to set): JAX uses its "
                      f"own thread count", RuntimeWarning, stacklevel=3)
        return
    if backend_started():
        warnings.warn(f"{SETTING} = {threads} has no effect: JAX already started its CPU backend in this process "
                      f"(with its own thread count); set it before anything in the process uses JAX, e.g. train from "
                      f"the td3walker command", RuntimeWarning, stacklevel=3)
        return
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, sorted(cores)[:threads])
    try:
        jax.devices("cpu")
        _started_with = threads
    finally:
        os.sched_setaffinity(0, cores)
