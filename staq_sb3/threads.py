"""CPU threads of StaQ's worker thread and of the main thread beside it.

StaQ runs the acting forward pass (and, with several gradient steps per call, the next TD target)
on one worker thread while the main thread takes the critic's gradient step (``overlap_acting``,
``overlap_targets``). Two things go wrong if nothing is done about threads:

- ``torch.set_num_threads`` reaches only the thread that calls it (its OpenMP and MKL settings are
  per thread): a thread that torch did not create starts with the library defaults, one OpenMP team
  as wide as the machine. After ``torch.set_num_threads(1)`` in the main thread (what
  ``rl_zoo3.train --num-threads 1`` does) MKL's dynamic thread count is also off, so each small
  product on the worker wakes a team that then spins on the other core;
- the main thread's own intra-op threads (torch's default: one per core) plus the worker exceed the
  cores, so the worker and the gradient step slow each other down.

:class:`Worker` is that thread: :func:`worker_initializer` makes it single-threaded, and
:func:`threads_beside_worker` caps the main thread at the cores the worker leaves free, for the
duration of ``learn()``. :func:`overlap_enabled` decides whether StaQ uses it.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

import torch as th

__all__ = ["Worker", "available_cores", "overlap_enabled", "threads_beside_worker", "worker_initializer"]

T = TypeVar("T")


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one, else ``os.cpu_count()``)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def worker_initializer() -> None:
    """Run first on the worker thread: one intra-op thread (OpenMP and MKL) for everything it computes."""
    th.set_num_threads(1)


@contextlib.contextmanager
def threads_beside_worker(active: bool) -> Iterator[int]:
    """Cap the calling (main) thread's intra-op threads at ``available_cores() - 1`` while a worker runs.

    On exit the main thread's own count is set again with ``torch.set_num_threads``, which also
    restores the default that new threads start from (the worker's initializer set it to 1).
    Yields the main thread's intra-op threads inside the block.

    :param active: whether a worker thread may run beside the main thread (else nothing changes).
    """
    threads = th.get_num_threads()
    if not active:
        yield threads
        return
    inside = max(1, min(threads, available_cores() - 1))
    if inside != threads:
        th.set_num_threads(inside)
    try:
        yield inside
    finally:
        th.set_num_threads(threads)


def overlap_enabled(setting: bool | None, device: th.device) -> bool:
    """StaQ's ``overlap_acting`` / ``overlap_targets``: as set, or by default on CPU with >= 2 cores."""
    if setting is None:
        return device.type == "cpu" and available_cores() >= 2
    return setting


class Worker:
    """StaQ's worker thread, started by the first :meth:`submit`: one thread, so that its jobs run in
    submission order, computing with one intra-op thread (:func:`worker_initializer`).

    A copy (``copy.deepcopy``, ``pickle``) is a new worker that has not started: a thread cannot be copied.
    """

    def __init__(self) -> None:
        self._executor: ThreadPoolExecutor | None = None

    @property
    def started(self) -> bool:
        return self._executor is not None

    def submit(self, fn: Callable[..., T], /, *args: Any) -> Future[T]:
        """Run ``fn(*args)`` on the worker thread after the jobs submitted before it."""
        if self._executor is None:
            self._executor = ThreadPoolExecutor(
                max_workers=1, thread_name_prefix="staq-worker", initializer=worker_initializer
            )
        return self._executor.submit(fn, *args)

    def __getstate__(self) -> dict[str, Any]:
        return {}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._executor = None
