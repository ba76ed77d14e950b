"""StaQ's acting pipeline, and the CPU threads of its worker thread and of the main thread beside it.

:class:`ActingPipeline` owns what runs beside the critic's gradient step: the stack's logits of each new
observation (for the next action, and for the replay row that stores the transition; SPEC Sec. 7), the
pending result and the join, and the minibatches drawn ahead of the gradient steps
(:meth:`ActingPipeline.minibatches`). Everything it computes is what the main thread would compute in the
same order: overlap changes when, never what.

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
import signal
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import torch as th

if TYPE_CHECKING:
    from staq_sb3.buffers import LogitsCache

__all__ = [
    "ActingPipeline",
    "Worker",
    "available_cores",
    "deferred_interrupts",
    "overlap_enabled",
    "threads_beside_worker",
    "worker_initializer",
]

T = TypeVar("T")
D = TypeVar("D")
Observations = np.ndarray | dict[str, np.ndarray]
LogitsFunction = Callable[[Observations], th.Tensor]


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


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold back SIGINT (Ctrl-C) inside the block and deliver it at its end, to the handler that was in place
    (Python's raises ``KeyboardInterrupt``): for a few in-place copies and assignments that must not be split.
    Only the main thread receives signals; elsewhere the block runs as it is."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received: list[tuple[int, Any]] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append((signum, frame)))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if received and callable(previous):
            previous(*received[0])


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


def stack_observations(observations: list[Any]) -> Observations:
    """``np.stack`` of observations, key by key for Dict observations."""
    if isinstance(observations[0], dict):
        return {key: np.stack([obs[key] for obs in observations]) for key in observations[0]}
    return np.stack(observations)


def copy_observations(obs: Observations) -> Observations:
    """A copy of a batch of observations (a dict of arrays for Dict observations): the env may reuse its arrays."""
    return {key: np.array(value) for key, value in obs.items()} if isinstance(obs, dict) else np.array(obs)


def next_state_logits(
    logits: LogitsFunction, new_obs: Observations, terminal: Observations | None, ended: list[int]
) -> tuple[th.Tensor, th.Tensor]:
    """(``xi`` of ``new_obs``, to act on next; ``xi`` of the transitions' next states, to store).

    They differ only for the envs in ``ended``: after a reset, ``new_obs`` is the next episode's first
    observation, and the stored next state is the final observation ``terminal``.
    """
    if not ended:
        xi = logits(new_obs)
        return xi, xi
    if isinstance(new_obs, np.ndarray) and isinstance(terminal, np.ndarray):
        # one pass over the stack for both (acting reads every slot's weights once per pass)
        both = logits(np.concatenate([new_obs, terminal]))
        xi, final = both[: len(new_obs)], both[len(new_obs) :]
    else:  # dict observations
        assert terminal is not None
        xi, final = logits(new_obs), logits(terminal)
    stored = xi.clone()
    stored[ended] = final
    return xi, stored


class ActingPipeline:
    """The stack's logits of each new observation, computed once for two uses: the next action, and the
    replay row of the transition (its next state's logits, SPEC Sec. 7).

    With ``overlap`` the forward pass runs on the :class:`Worker` while the main thread takes the critic's
    gradient step: the buffer marks the row as being written (a reader of that row waits for it,
    :meth:`~staq_sb3.buffers.LogitsCache.begin_row`) and the next action waits for the result. :meth:`join`
    waits for everything (before the stack changes, before saving); :meth:`forget` drops the acting logits
    (after a policy update, at a reset). Not pickled: a copy is a new pipeline, with nothing pending.
    """

    def __init__(self) -> None:
        self._worker = Worker()
        self._logits: th.Tensor | Future[th.Tensor] | None = None

    @property
    def worker(self) -> Worker:
        return self._worker

    @property
    def idle(self) -> bool:
        """No acting forward pass is running on the worker."""
        return not (isinstance(self._logits, Future) and not self._logits.done())

    def submit(
        self,
        logits: LogitsFunction,
        new_obs: Observations,
        terminal: Observations | None,
        ended: list[int],
        buffer: LogitsCache,
        overlap: bool,
    ) -> None:
        """Compute ``xi`` of ``new_obs`` (to act on) and of the stored next states (into the buffer's newest row)."""
        self.join()
        row = buffer.newest_row
        if not overlap:
            self._logits, stored = next_state_logits(logits, new_obs, terminal, ended)
            buffer.write_row(row, stored)
            return
        new_obs = copy_observations(new_obs)

        def job() -> th.Tensor:
            try:
                acting, stored = next_state_logits(logits, new_obs, terminal, ended)
            except BaseException as error:
                buffer.fail_row(row, error)
                raise
            buffer.finish_row(row, stored)
            return acting

        buffer.begin_row(row)
        self._logits = self._worker.submit(job)

    def acting_logits(self, logits: LogitsFunction, obs: Observations) -> th.Tensor:
        """``xi`` of ``obs`` (the last observation): the pipeline's result, waited for, or computed now."""
        if isinstance(self._logits, Future):
            self._logits = self._logits.result()
        if self._logits is None:
            self._logits = logits(obs)
        return self._logits

    def join(self) -> None:
        """Wait for the pending forward pass (its error, if any, is raised here)."""
        if isinstance(self._logits, Future):
            self._logits = self._logits.result()

    def forget(self) -> None:
        """Drop the acting logits (after waiting): the stack or the observation changed."""
        self.join()
        self._logits = None

    def minibatches(
        self, n: int, draw: Callable[[], D], compute: Callable[[D], T], prefetch: Callable[[int], bool]
    ) -> Iterator[T]:
        """``compute(draw())`` ``n`` times, for ``n`` gradient steps.

        Each minibatch's randomness is drawn on the calling thread (``draw``: replay indices, the target's
        action samples), the next one *before* the current step is taken, in both modes: the random
        streams are consumed in one order whatever runs where. ``compute`` (gathering the rows, the TD
        target) runs on the worker while step ``s`` is taken when ``prefetch(s)`` (and the worker is idle),
        else on the calling thread after step ``s``.
        """
        if n <= 0:
            return
        draws = draw()
        pending: Future[T] | None = None
        try:
            for step in range(n):
                item = pending.result() if pending is not None else compute(draws)
                pending = None
                if step + 1 < n:
                    draws = draw()
                    if prefetch(step) and self.idle:
                        pending = self._worker.submit(compute, draws)
                yield item
        finally:  # a step that raised: nothing of this call may still run once it has returned
            if pending is not None:
                wait([pending])

    def __getstate__(self) -> dict[str, Any]:
        return {}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__()  # type: ignore[misc]
