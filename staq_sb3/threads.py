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
:func:`threads_beside_worker` caps the main thread at the cores the worker leaves free while it runs.
:func:`overlap_enabled` says whether StaQ uses it: as set, or, by default (``None``), as an
:class:`OverlapTuner` measures it to be worth it on the machine at hand; :class:`WorkerScheduling` (a mixin of
StaQ) applies that during ``learn()``, so that the algorithm itself holds no scheduling.
"""

from __future__ import annotations

import contextlib
import os
import signal
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
import torch as th

if TYPE_CHECKING:
    from staq_sb3.buffers import LogitsCache

__all__ = [
    "ActingPipeline",
    "MainThreads",
    "OverlapTuner",
    "Worker",
    "WorkerScheduling",
    "available_cores",
    "deferred_interrupts",
    "main_thread_count",
    "overlap_enabled",
    "overlap_possible",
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


class MainThreads:
    """The main thread's intra-op threads during ``learn()``: capped at the cores a worker leaves
    (:func:`main_thread_count`) while a worker runs beside it, ``threads`` otherwise."""

    def __init__(self, threads: int) -> None:
        self.threads = threads

    def beside_worker(self, active: bool) -> None:
        wanted = main_thread_count(active, self.threads)
        if th.get_num_threads() != wanted:
            th.set_num_threads(wanted)


@contextlib.contextmanager
def threads_beside_worker(active: bool) -> Iterator[MainThreads]:
    """Cap the calling (main) thread's intra-op threads at ``available_cores() - 1`` while a worker runs.

    Yields a :class:`MainThreads`, whose :meth:`~MainThreads.beside_worker` moves the cap as the worker is
    switched on or off. On exit the main thread's own count is set again with ``torch.set_num_threads``, which
    also restores the default that new threads start from (the worker's initializer set it to 1).

    :param active: whether a worker thread runs beside the main thread at the start.
    """
    main = MainThreads(th.get_num_threads())
    main.beside_worker(active)
    try:
        yield main
    finally:
        th.set_num_threads(main.threads)


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold back SIGINT (Ctrl-C) inside the block and deliver it at its end, to the handler that was in place:
    Python's raises ``KeyboardInterrupt``, ``SIG_DFL`` ends the process as Ctrl-C would have, ``SIG_IGN`` drops
    it. For a few in-place copies and assignments that must not be split. Only the main thread receives
    signals; elsewhere, or where the handler was not set from Python (it cannot be put back), the block runs as
    it is."""
    previous = signal.getsignal(signal.SIGINT)
    if threading.current_thread() is not threading.main_thread() or previous is None:
        yield
        return
    received: list[int] = []
    signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
        if received:
            signal.raise_signal(signal.SIGINT)  # to the handler now in place, before this returns


def overlap_possible(device: th.device) -> bool:
    """A worker thread can run beside the main one: the device is the CPU and there are >= 2 cores."""
    return device.type == "cpu" and available_cores() >= 2


def main_thread_count(beside_worker: bool, threads: int) -> int:
    """The main thread's intra-op threads: ``threads``, or the cores a running worker leaves (at least 1)."""
    return max(1, min(threads, available_cores() - 1)) if beside_worker else threads


class OverlapTuner:
    """StaQ's ``overlap_acting=None`` / ``overlap_targets=None`` ("auto"): the worker thread is used where it makes
    ``learn()`` faster *on the machine at hand*, and only there.

    Whether it does depends on the CPU (two cores that share execution units or memory bandwidth slow each other
    down), on the networks (a tiny critic's gradient step leaves nothing to overlap) and on the stack's size
    (acting costs ``M`` network reads). So it is measured, not modelled: once learning runs with a stack of 1
    network, and again each time the stack has grown ``growth`` times (1, 4, 16, 64, 256 networks, and full),
    ``window`` environment steps are timed with the worker and without it, alternately, twice each
    (with, without, with, without: drifts cancel); the worker is kept if its steps took at most ``1 - margin``
    of the others' on average *and* each window with it was faster than each window without it (a gain
    smaller than the windows' own noise is no gain). Off is the default and wins ties. Results do not depend on the choice (overlap changes
    when things run, never what they compute), so switching is safe at any step. A window that contains a
    policy update (:meth:`interrupt`) is timed again.

    :param clock: seconds (``time.perf_counter``; tests pass their own).
    """

    window = 128
    margin = 0.03
    growth = 4

    def __init__(self, clock: Callable[[], float] = time.perf_counter) -> None:
        self._clock = clock
        self.enabled = False
        self.decisions: list[tuple[int, bool, float, float]] = []
        """(stack size, worker on, seconds per step with it, without it) of every decision made."""
        self._decided_size = 0
        self._plan: list[bool] = []  # the modes of the windows still to time
        self._times: dict[bool, list[float]] = {True: [], False: []}
        self._start = 0.0
        self._steps = 0
        self._size = 0

    @property
    def measuring(self) -> bool:
        return bool(self._plan)

    def mode(self) -> bool:
        """Whether to use the worker now: the current window's mode while measuring, else the decision."""
        return self._plan[0] if self._plan else self.enabled

    def step(self, stack_size: int, capacity: int) -> None:
        """After each environment step while learning, with the stack's size (0: nothing to time yet)."""
        now = self._clock()
        if not self._plan:
            grown = stack_size >= max(1, self.growth * self._decided_size)
            filled = stack_size == capacity and self._decided_size != capacity
            if stack_size >= 1 and (grown or filled):
                self._plan, self._times, self._size = [True, False, True, False], {True: [], False: []}, stack_size
                self._start, self._steps = now, 0
            return
        self._steps += 1
        if self._steps < self.window:
            return
        self._times[self._plan.pop(0)].append((now - self._start) / self._steps)
        self._start, self._steps = now, 0
        if not self._plan:
            on, off = statistics.mean(self._times[True]), statistics.mean(self._times[False])
            self.enabled = on <= (1 - self.margin) * off and max(self._times[True]) < min(self._times[False])
            self._decided_size = self._size
            self.decisions.append((self._size, self.enabled, on, off))

    def interrupt(self) -> None:
        """The current window holds an unusual step (a policy update): time it again."""
        if self._plan:
            self._start, self._steps = self._clock(), 0


def overlap_enabled(setting: bool | None, device: th.device, tuner: OverlapTuner | None = None) -> bool:
    """StaQ's ``overlap_acting`` / ``overlap_targets``: as set; ``None``: as ``tuner`` decides where a worker
    can run (:func:`overlap_possible`), else off."""
    if setting is not None:
        return setting
    return overlap_possible(device) and tuner is not None and tuner.mode()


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
            try:
                self._logits, stored = next_state_logits(logits, new_obs, terminal, ended)
            except BaseException as error:  # an interrupt mid-forward: the row is recomputed before any read
                buffer.fail_row(row, error)
                raise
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
        try:
            self._logits = self._worker.submit(job)
        except BaseException as error:  # nothing will write the row
            buffer.fail_row(row, error)
            raise

    def acting_logits(self, logits: LogitsFunction, obs: Observations) -> th.Tensor:
        """``xi`` of ``obs`` (the last observation): the pipeline's result, waited for, or computed now."""
        self.join()
        if self._logits is None:
            self._logits = logits(obs)
        return self._logits

    def join(self) -> None:
        """Wait for the pending forward pass; its error, if any, is raised here, once (the next call computes
        anew; the buffer row it was for is stale until recomputed)."""
        if isinstance(self._logits, Future):
            future, self._logits = self._logits, None
            self._logits = future.result()

    def forget(self) -> None:
        """Drop the acting logits (after waiting): the stack or the observation changed."""
        self.join()
        self._logits = None

    def held(self) -> th.Tensor | None:
        """The acting logits of the last observation (after waiting), or None: what a checkpoint keeps."""
        self.join()
        assert not isinstance(self._logits, Future)
        return self._logits

    def hold(self, logits: th.Tensor | None) -> None:
        """Take ``logits`` as the acting logits of the last observation (a resumed checkpoint's)."""
        self.join()
        self._logits = logits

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


_LEARNING = threading.Lock()
"""Makes "is this model in learn()?" and "now it is" one step."""


class WorkerScheduling:
    """Mixin of :class:`~staq_sb3.staq.StaQ`: the acting pipeline (``_acting``) and when its worker thread runs.

    During ``learn()`` the main thread's intra-op threads leave the worker its core while it is in use
    (:func:`threads_beside_worker`); with ``overlap_acting`` or ``overlap_targets`` left at ``None`` the worker's
    use is timed and decided after every environment step (:class:`OverlapTuner`, logged as ``train/overlap``).
    None of this state is saved: a loaded model starts its own idle pipeline and tuner; a copy (``copy.deepcopy``,
    ``pickle``) starts its own idle pipeline and keeps the tuner's decisions.
    """

    # set by StaQ and SB3
    overlap_acting: bool | None
    overlap_targets: bool | None
    device: th.device
    actor: Any
    logger: Any
    verbose: int
    num_timesteps: int
    learning_starts: int
    _UNSAVED = ("_acting", "_tuner", "_last_decision", "_main_threads", "_learning_in")

    def _new_worker_state(self) -> None:
        self._acting = ActingPipeline()  # the worker thread and what it computes
        self._tuner = OverlapTuner()  # the worker's auto setting
        self._last_decision: tuple[int, bool, float, float] | None = None
        self._main_threads: MainThreads | None = None
        self._learning_in: int | None = None  # the thread running learn(), if any

    def _worker_in_use(self) -> bool:
        return overlap_enabled(self.overlap_acting, self.device, self._tuner) or overlap_enabled(
            self.overlap_targets, self.device, self._tuner
        )

    def learn(self, *args: Any, **kwargs: Any) -> Any:
        with _LEARNING:  # one learn() at a time: a second one (another thread, a callback) is refused
            running = getattr(self, "_learning_in", None)
            if running is not None:
                raise RuntimeError(
                    f"{type(self).__name__}.learn() is already running (thread {running}): one model trains in one "
                    "learn() at a time; wait for it, or train a copy (copy.deepcopy(model)) in the other thread"
                )
            self._learning_in = threading.get_ident()
        try:
            with threads_beside_worker(self._worker_in_use()) as self._main_threads:
                return super().learn(*args, **kwargs)  # type: ignore[misc]
        finally:
            try:
                self._acting.join()  # may raise the worker's error: learn() is over all the same
            finally:
                self._main_threads = None
                self._learning_in = None

    def _on_step(self) -> None:
        """After every environment step: the worker's auto setting is timed and decided."""
        super()._on_step()  # type: ignore[misc]
        if None not in (self.overlap_acting, self.overlap_targets) or not overlap_possible(self.device):
            return
        before = self._worker_in_use()
        learning = self.num_timesteps > self.learning_starts
        self._tuner.step(len(self.actor) if learning else 0, self.actor.capacity)
        if self._tuner.decisions and self._tuner.decisions[-1] is not self._last_decision:
            self._last_decision = self._tuner.decisions[-1]
            size, on, t_on, t_off = self._last_decision
            self.logger.record("train/overlap", int(on))
            if self.verbose >= 1:
                print(
                    f"StaQ: worker thread {'on' if on else 'off'} for a stack of {size} "
                    f"({t_on * 1e3:.2f} ms a step with it, {t_off * 1e3:.2f} ms without)"
                )
        if self._main_threads is not None and self._worker_in_use() != before:
            self._main_threads.beside_worker(self._worker_in_use())

    def __getstate__(self) -> dict[str, Any]:
        # A pending result cannot be pickled (copy.deepcopy, pickle.dumps); the pipeline copies as a new one
        self._acting.join()
        return {**self.__dict__, "_learning_in": None, "_main_threads": None}  # a copy is not learning

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), *self._UNSAVED]  # type: ignore[misc]

    @classmethod
    def load(cls, path: Any, env: Any = None, **kwargs: Any) -> Any:
        model = super().load(path, env=env, **kwargs)  # type: ignore[misc]
        model._new_worker_state()
        return model
