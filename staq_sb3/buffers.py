"""Replay buffers that also store the current policy's logits of every next state (SPEC Sec. 7).

The logits cache is one mixin (:class:`LogitsCache`) over SB3's two buffers: :class:`LogitsReplayBuffer`
(``ReplayBuffer``: Box, Discrete, ... observations) and :class:`DictLogitsReplayBuffer`
(``DictReplayBuffer``: Dict observations).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Mapping
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize

from staq_sb3.epmd import PolicyUpdate, apply_to_logits

Observations = th.Tensor | TensorDict
QFunction = Callable[[Observations], th.Tensor]


class LogitsReplayBufferSamples(NamedTuple):
    """SB3's ``ReplayBufferSamples`` plus ``next_logits`` ``(batch, n_actions)``: ``xi_k(s')``."""

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    next_logits: th.Tensor
    discounts: th.Tensor | None = None


class DictLogitsReplayBufferSamples(NamedTuple):
    """SB3's ``DictReplayBufferSamples`` plus ``next_logits`` ``(batch, n_actions)``."""

    observations: TensorDict
    actions: th.Tensor
    next_observations: TensorDict
    dones: th.Tensor
    rewards: th.Tensor
    next_logits: th.Tensor
    discounts: th.Tensor | None = None


class LogitsCache:
    """The logits cache of a replay buffer: ``next_logits`` ``(buffer_size, n_envs, n_actions)``, float32.

    ``next_logits[i, e]`` is ``xi(s')`` of the stored next observation under the *current* policy.
    New rows get the logits the actor computed anyway (:meth:`write_row`, or from the acting pipeline's
    worker thread: :meth:`begin_row` marks the row, :meth:`finish_row` writes it, and a reader of that row
    waits for it); at every policy update :meth:`refreshed_logits` applies the same EPMD step to all rows,
    exactly, with two network evaluations per row whatever the memory size, into a new tensor that the
    caller commits (an interrupted refresh leaves the cache as it was). The logits live on the buffer's
    device (a torch tensor, unlike SB3's numpy arrays), so that on a GPU neither acting nor refreshing
    copies them to the host.

    Mixed into an SB3 buffer (first in the bases): its ``__init__`` runs the buffer's, then makes the cache.
    """

    buffer_size: int
    n_envs: int
    pos: int
    full: bool
    device: th.device
    obs_shape: tuple[int, ...]
    optimize_memory_usage: bool
    observations: Any
    next_observations: Any
    to_torch: Callable[..., th.Tensor]
    _normalize_obs: Callable[..., Any]

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
    ) -> None:
        """The SB3 buffer's ``__init__`` (next in the bases), then an all-zero cache."""
        if not isinstance(action_space, spaces.Discrete):
            raise ValueError(
                f"action_space={action_space} is invalid: {type(self).__name__} needs a Discrete action space"
            )
        super().__init__(  # type: ignore[call-arg]
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.n_actions = int(action_space.n)
        self._next_logits = th.zeros((self.buffer_size, self.n_envs, self.n_actions), device=self.device)
        self._init_row_state()

    def _init_row_state(self) -> None:
        self._writing: int | None = None  # a row whose logits another thread is computing
        self._row_error: BaseException | None = None
        self._row_ready = threading.Event()
        self._row_ready.set()
        self.stale_rows: set[int] = getattr(self, "stale_rows", set())
        """Rows whose logits could not be computed (an interrupt, an error): to recompute before any read."""

    # -- rows written by the acting pipeline ---------------------------------------------------------------
    @property
    def newest_row(self) -> int:
        """The row of the transition added last."""
        return (self.pos - 1) % self.buffer_size

    def write_row(self, row: int, logits: th.Tensor) -> None:
        """Set the logits of ``row`` ``(n_envs, n_actions)``."""
        self.wait_for_rows()
        self._next_logits[row] = th.as_tensor(logits, device=self.device)
        self.stale_rows.discard(row)

    def begin_row(self, row: int) -> None:
        """``row``'s logits are being computed elsewhere: a read of that row waits for :meth:`finish_row` (no longer
        stale: :meth:`fail_row` marks it so again if the computation fails)."""
        self.wait_for_rows()
        self._writing, self._row_error = row, None
        self._row_ready.clear()
        self.stale_rows.discard(row)

    def finish_row(self, row: int, logits: th.Tensor) -> None:
        """Write the logits of the row marked by :meth:`begin_row` (from any thread) and release its readers."""
        self._next_logits[row] = logits
        self.stale_rows.discard(row)
        self._writing = None
        self._row_ready.set()

    def fail_row(self, row: int, error: BaseException) -> None:
        """The logits of ``row`` could not be computed (from any thread): the row is stale until rewritten."""
        self.stale_rows.add(row)
        self._row_error = error
        self._writing = None
        self._row_ready.set()

    def wait_for_rows(self, rows: np.ndarray | None = None) -> None:
        """Wait until the row being written (if any, and if among ``rows``; all rows by default) is written."""
        row = self._writing
        if row is None or (rows is not None and not np.any(rows == row)):
            return
        self._row_ready.wait()

    def row_next_observations(self, row: int) -> np.ndarray | dict[str, np.ndarray]:
        """The next observations of ``row``, ``(n_envs, *obs_shape)`` (a dict of them for Dict spaces)."""
        raise NotImplementedError

    @property
    def next_logits(self) -> th.Tensor:
        """``(buffer_size, n_envs, n_actions)``: ``xi(s')`` of every stored next state (current policy)."""
        self.wait_for_rows()
        return self._next_logits

    @next_logits.setter
    def next_logits(self, value: th.Tensor) -> None:
        self.wait_for_rows()
        self._next_logits = value

    def __getstate__(self) -> dict[str, Any]:
        self.wait_for_rows()
        state = self.__dict__.copy()
        for key in ("_writing", "_row_error", "_row_ready"):
            del state[key]
        state["_next_logits"] = self._next_logits.cpu()  # loadable without the device it was saved on
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._init_row_state()  # keeps the stale rows

    def size(self) -> int:
        return self.buffer_size if self.full else self.pos

    # -- sampling: the draws apart from the reads -------------------------------------------------------------
    def draw(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """The (row, env) pairs of a minibatch, drawn as SB3's ``sample`` draws them (same calls, same order)."""
        if self.optimize_memory_usage and self.full:
            batch_inds = (np.random.randint(1, self.buffer_size, size=batch_size) + self.pos) % self.buffer_size
        else:
            upper_bound = self.buffer_size if self.full else self.pos
            batch_inds = np.random.randint(0, upper_bound, size=batch_size)
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        return batch_inds, env_indices

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> Any:
        """SB3's ``sample``, with the cached logits of the drawn rows."""
        return self.samples_at(*self.draw(batch_size), env=env)

    def samples_at(self, batch_inds: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None = None) -> Any:
        """The transitions ``(batch_inds, env_indices)`` as SB3's ``_get_samples`` gives them, plus ``next_logits``."""
        raise NotImplementedError

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> Any:
        """SB3's ``_get_samples``: the env indices drawn here, as SB3 draws them."""
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        return self.samples_at(batch_inds, env_indices, env)

    def _next_logits_of(self, batch_inds: np.ndarray, env_indices: np.ndarray) -> th.Tensor:
        """The cached logits of the sampled (row, env) pairs, waiting for a row being written that was drawn."""
        self.wait_for_rows(batch_inds)
        stale = self.stale_rows.intersection(np.asarray(batch_inds).tolist())
        if stale:
            raise RuntimeError(f"replay rows {sorted(stale)} have no logits yet (their computation was interrupted)")
        return self._next_logits[
            th.as_tensor(batch_inds, device=self.device), th.as_tensor(env_indices, device=self.device)
        ]

    # -- policy updates --------------------------------------------------------------------------------------
    @th.no_grad()
    def refreshed_logits(
        self,
        update: PolicyUpdate,
        q_new: QFunction,
        q_evicted: QFunction | None,
        env: VecNormalize | None = None,
        chunk_size: int = 8192,
    ) -> th.Tensor:
        """The cache after a policy update (SPEC Sec. 7), as a new tensor; the cache itself is not changed.

        :param update: the EPMD step being applied to the actor.
        :param q_new: maps a batch of observations (a tensor, or a dict of them) to the pushed network's Q-values.
        :param q_evicted: the same for the network being evicted (``None`` if nothing is evicted).
        :param env: the ``VecNormalize`` wrapper, if any.
        :param chunk_size: rows evaluated per forward pass.
        """
        logits = self.next_logits.clone()
        n = self.size()
        flat = logits[:n].view(n * self.n_envs, self.n_actions)  # a view: updated in place
        for rows, obs in self._stored_next_observation_chunks(env, chunk_size):
            q_old = q_evicted(obs) if update.evicts and q_evicted is not None else None
            flat[rows] = apply_to_logits(flat[rows], update, q_new(obs), q_old)
        return logits

    @th.no_grad()
    def recomputed_logits(
        self, logits: QFunction, env: VecNormalize | None = None, chunk_size: int = 8192
    ) -> th.Tensor:
        """The cache computed anew with ``logits`` (the stack's forward pass) on every stored next state: the
        paper's full recompute, ``size * n_envs * M`` network evaluations. A new tensor; the cache is not changed."""
        out = th.zeros_like(self._next_logits)
        n = self.size()
        flat = out[:n].view(n * self.n_envs, self.n_actions)
        for rows, obs in self._stored_next_observation_chunks(env, chunk_size):
            flat[rows] = logits(obs)
        return out

    def _stored_next_observation_chunks(
        self, env: VecNormalize | None, chunk_size: int
    ) -> Iterator[tuple[slice, Observations]]:
        n = self.size()
        next_obs = self.stored_next_observations()
        for start in range(0, n * self.n_envs, chunk_size):
            rows = slice(start, min(start + chunk_size, n * self.n_envs))
            yield rows, self._observations_to_torch(self._normalize_obs(_take_rows(next_obs, rows), env))

    def stored_next_observations(self) -> np.ndarray | dict[str, np.ndarray]:
        """Next observations of every stored transition, ``(size, n_envs, *obs_shape)`` (a dict of them for Dict spaces)."""
        raise NotImplementedError

    def _observations_to_torch(self, obs: np.ndarray | dict[str, np.ndarray]) -> Observations:
        if isinstance(obs, Mapping):
            return {key: self.to_torch(value) for key, value in obs.items()}
        return self.to_torch(obs)


def _take_rows(obs: np.ndarray | dict[str, np.ndarray], rows: slice) -> np.ndarray | dict[str, np.ndarray]:
    """``rows`` of the flattened ``(size * n_envs, ...)`` view of stored observations (a dict: of each key)."""
    if isinstance(obs, Mapping):
        return {key: value.reshape(-1, *value.shape[2:])[rows] for key, value in obs.items()}
    return obs.reshape(-1, *obs.shape[2:])[rows]


class LogitsReplayBuffer(LogitsCache, ReplayBuffer):
    """SB3 ``ReplayBuffer`` with the logits cache of :class:`LogitsCache`.

    With ``optimize_memory_usage=True`` SB3 cannot tell truncations from terminations
    (``handle_timeout_termination=False``): truncated episodes are then treated as terminated.
    With ``VecNormalize``, observations are stored unnormalised (as in SB3) and the cached logits of a
    row are those of the observation normalised with the statistics of the moment it was computed.
    """

    def stored_next_observations(self) -> np.ndarray:
        """Next observations of every stored transition, ``(size, n_envs, *obs_shape)``."""
        n = self.size()
        if self.optimize_memory_usage:
            return self.observations[(np.arange(n) + 1) % self.buffer_size]
        return self.next_observations[:n]

    def row_next_observations(self, row: int) -> np.ndarray:
        if self.optimize_memory_usage:
            return self.observations[(row + 1) % self.buffer_size]
        return self.next_observations[row]

    def samples_at(
        self, batch_inds: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None = None
    ) -> LogitsReplayBufferSamples:
        # As SB3's ReplayBuffer._get_samples, with the drawn env indices, for the logits too
        if self.optimize_memory_usage:
            next_obs = self.observations[(batch_inds + 1) % self.buffer_size, env_indices, :]
        else:
            next_obs = self.next_observations[batch_inds, env_indices, :]
        data: tuple[Any, ...] = (
            self._normalize_obs(self.observations[batch_inds, env_indices, :], env),
            self.actions[batch_inds, env_indices, :],
            self._normalize_obs(next_obs, env),
            # Only dones that are terminations, not time-limit truncations
            (self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1),
            self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env),
        )
        next_logits = self._next_logits_of(batch_inds, env_indices)
        return LogitsReplayBufferSamples(*tuple(map(self.to_torch, data)), next_logits=next_logits)


class DictLogitsReplayBuffer(LogitsCache, DictReplayBuffer):
    """SB3 ``DictReplayBuffer`` (Dict observations) with the logits cache of :class:`LogitsCache`.

    As SB3's, it has no ``optimize_memory_usage`` variant.
    """

    def stored_next_observations(self) -> dict[str, np.ndarray]:
        """Next observations of every stored transition, ``{key: (size, n_envs, *shape)}``."""
        n = self.size()
        return {key: obs[:n] for key, obs in self.next_observations.items()}

    def row_next_observations(self, row: int) -> dict[str, np.ndarray]:
        return {key: obs[row] for key, obs in self.next_observations.items()}

    def samples_at(
        self, batch_inds: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None = None
    ) -> DictLogitsReplayBufferSamples:
        # As SB3's DictReplayBuffer._get_samples, with the drawn env indices, for the logits too
        obs = self._normalize_obs({key: o[batch_inds, env_indices, :] for key, o in self.observations.items()}, env)
        next_obs = self._normalize_obs(
            {key: o[batch_inds, env_indices, :] for key, o in self.next_observations.items()}, env
        )
        # Only dones that are terminations, not time-limit truncations
        dones = self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])
        return DictLogitsReplayBufferSamples(
            observations=self._observations_to_torch(obs),  # type: ignore[arg-type]
            actions=self.to_torch(self.actions[batch_inds, env_indices]),
            next_observations=self._observations_to_torch(next_obs),  # type: ignore[arg-type]
            dones=self.to_torch(dones).reshape(-1, 1),
            rewards=self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env)),
            next_logits=self._next_logits_of(batch_inds, env_indices),
        )
