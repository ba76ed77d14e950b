"""What keeps the replay buffer's cached logits those of the stack, whatever happens to either (SPEC Sec. 7).

The cache (:class:`~staq_sb3.buffers.LogitsCache`) follows the stack through policy updates by the
incremental rule. Everything else that changes the stack or the observations the stack sees is handled here,
in :class:`CacheUpkeep`, a mixin of :class:`~staq_sb3.staq.StaQ` (before SB3's ``OffPolicyAlgorithm`` in its bases):

- **parameters loaded** into a model that has data (``set_parameters``, all or nothing) and **a replay buffer
  loaded** whose logits belong to another stack (``load_replay_buffer``, told by a stamp saved with the buffer):
  the cache is recomputed from the stack (the paper's full recompute, ``size * n_envs * M`` network
  evaluations; the time is printed with ``verbose >= 1``);
- **VecNormalize's observation statistics**: the cache holds logits of observations normalised with the
  statistics of the moment they were computed. While the statistics are frozen (``training=False``) the cache
  is exact; when they changed since (a new ``VecNormalize``, edited statistics) the cache is recomputed at the
  next ``learn()`` or policy update. While they move at every step (``training=True``, what RL-Zoo's
  ``normalize: true`` gives), no cache can follow them, so every minibatch's next-state logits are computed
  from the stack itself (``M`` network evaluations per sampled state; a warning says so): exact, slower.
"""

from __future__ import annotations

import pathlib
import time
import warnings
from typing import Any

import torch as th
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.vec_env import VecNormalize

from staq_sb3.buffers import LogitsCache
from staq_sb3.guards import ObservationStatistics, check_optimizer_state, observation_statistics, restored_on_error

STALE = ("stale",)
"""What ``_cache_statistics`` holds while the cache is not known to be the stack's (equal to no statistics)."""


class CacheUpkeep:
    """Mixin of :class:`~staq_sb3.staq.StaQ`: see the module docstring."""

    # set by StaQ and SB3
    policy: Any
    actor: Any
    replay_buffer: LogitsCache | None
    verbose: int
    _vec_normalize_env: VecNormalize | None
    _n_policy_updates: int
    _acting: Any
    _cache_statistics: ObservationStatistics

    def _cache_is_current(self) -> bool:
        """Whether the cached logits are those of the stack on the observations as the stack sees them now."""
        statistics = observation_statistics(self._vec_normalize_env)
        return statistics != "live" and statistics == self._cache_statistics

    def _repair_rows(self) -> None:
        """Compute the logits of rows whose computation was interrupted (a Ctrl-C while acting, an error on the
        worker thread) from the stack: one row of ``n_envs`` next states each."""
        buffer = self.replay_buffer
        if buffer is None or not buffer.stale_rows:
            return
        buffer.wait_for_rows()
        for row in sorted(buffer.stale_rows):
            obs = buffer._normalize_obs(buffer.row_next_observations(row), self._vec_normalize_env)
            buffer.write_row(row, self.policy.logits(buffer._observations_to_torch(obs)).detach())

    def _rebuild_cache(self) -> None:
        """Recompute every cached logit from the stack, for the observation statistics of now (nothing while
        they move at every step: the cache is not used then). Interrupted, it leaves the cache marked stale."""
        statistics = observation_statistics(self._vec_normalize_env)
        if statistics == "live" or self.replay_buffer is None:
            self._cache_statistics = statistics
            return
        self._cache_statistics = STALE
        start = time.perf_counter()
        rows_per_pass = max(16, 2**16 // max(1, len(self.actor)))  # bounds the activations of M networks
        with th.no_grad():
            logits = self.replay_buffer.recomputed_logits(
                self.policy.logits, env=self._vec_normalize_env, chunk_size=rows_per_pass
            )
        self.replay_buffer.next_logits = logits
        self.replay_buffer.stale_rows.clear()
        self._cache_statistics = statistics
        if self.verbose >= 1 and self.replay_buffer.size() > 0:
            elapsed = time.perf_counter() - start
            print(f"StaQ: recomputed the logits of {self.replay_buffer.size()} replay rows in {elapsed:.1f} s")

    def _stack_stamp(self) -> tuple[int, int, float, float]:
        """Tells stacks apart: the policy updates made, the networks held, checksums of their weights and of
        every tensor they store."""
        n = len(self.actor)
        stored = self.actor.stored(slice(0, n))
        checksum = sum(float(t.double().sum()) for t in stored.values() if t.is_floating_point())
        return self._n_policy_updates, n, float(self.actor.slot_weights.double().sum()), checksum

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        result = super()._setup_learn(*args, **kwargs)  # type: ignore[misc]
        statistics = observation_statistics(self._vec_normalize_env)
        if statistics == "live":
            warnings.warn(
                "VecNormalize normalises observations with statistics that move at every step (training=True): "
                "StaQ's cache of replay logits cannot follow them exactly, so every minibatch's next-state logits "
                "are computed from the stack (M network evaluations per sampled state, SPEC Sec. 7). To keep the "
                "cache, freeze the statistics (env.training = False) or use VecNormalize(norm_obs=False)",
                stacklevel=4,
            )
        if statistics != self._cache_statistics:
            self._rebuild_cache()
        return result

    def set_parameters(
        self, load_path_or_dict: str | pathlib.Path | dict[str, Any], exact_match: bool = True, device: Any = "auto"
    ) -> None:
        """SB3's ``set_parameters``, all or nothing: every tensor and the stacks' state are checked before anything
        is written (a refused file raises ``ValueError`` and changes nothing), and the cached replay logits are
        recomputed for the stack that was loaded."""
        if isinstance(load_path_or_dict, dict):
            params = dict(load_path_or_dict)
        else:
            _, params, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        if "policy" in params:
            params["policy"] = self.policy.check_state_dict(params["policy"], strict=exact_match)
        if "policy.optimizer" in params:
            check_optimizer_state(self.policy.optimizer, params["policy.optimizer"])
        previous, self._cache_statistics = self._cache_statistics, STALE
        try:
            with restored_on_error(self.policy, self.policy.optimizer):
                super().set_parameters(params, exact_match=exact_match, device=device)  # type: ignore[misc]
        except BaseException:
            self._cache_statistics = previous  # nothing was loaded
            raise
        self._acting.forget()
        self._rebuild_cache()

    def load_replay_buffer(self, path: str | pathlib.Path | Any, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer`` after checking that the buffer fits (:class:`~staq_sb3.guards.DataGuards`);
        the cached logits move to this model's device, and are recomputed if they were saved for another stack."""
        self._acting.join()
        own, previous = self.replay_buffer, self._cache_statistics
        self._cache_statistics = STALE  # until the new buffer is known to hold this stack's logits
        try:
            super().load_replay_buffer(path, truncate_last_traj)  # type: ignore[misc]
        except BaseException:
            if self.replay_buffer is own:
                self._cache_statistics = previous  # refused: the model's own buffer is still in place
            raise
        assert self.replay_buffer is not None
        self.replay_buffer.next_logits = self.replay_buffer.next_logits.to(self.policy.device)
        stamp = getattr(self.replay_buffer, "stamp", None)  # none on a buffer saved before 0.2.0
        stack, statistics = stamp if isinstance(stamp, tuple) and len(stamp) == 2 else (None, STALE)
        if stack == self._stack_stamp():
            self._cache_statistics = statistics  # this stack's logits, computed under these statistics
        else:
            self._rebuild_cache()

    def save_replay_buffer(self, path: str | pathlib.Path | Any) -> None:
        """SB3's ``save_replay_buffer``, with a stamp of the stack and the observation statistics of its logits."""
        self._acting.join()
        if self.replay_buffer is not None:
            self._repair_rows()
            self.replay_buffer.stamp = (self._stack_stamp(), self._cache_statistics)
        super().save_replay_buffer(path)  # type: ignore[misc]
