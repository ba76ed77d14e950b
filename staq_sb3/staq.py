"""StaQ: finite-memory entropy-regularised policy mirror descent with a stack of Q-networks."""

from __future__ import annotations

import json
import math
import pathlib
import zipfile
from concurrent.futures import Future
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import LinearSchedule

from staq_sb3.buffers import DictLogitsReplayBuffer, LogitsCache, LogitsReplayBuffer, LogitsReplayBufferSamples
from staq_sb3.envs import check_atari_available
from staq_sb3.epmd import entropy_weight, mirror_descent_coefficients, policy_update
from staq_sb3.guards import DataGuards, check_observation
from staq_sb3.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, StaQPolicy
from staq_sb3.stacked import QStack
from staq_sb3.threads import Worker, overlap_enabled, threads_beside_worker
from staq_sb3.validation import STAQ_ARGUMENTS, check_discrete_action_space, staq_relations, validated

SelfStaQ = TypeVar("SelfStaQ", bound="StaQ")


class StaQ(DataGuards, OffPolicyAlgorithm):
    """StaQ (finite-memory entropy-regularised Policy Mirror Descent with a stack of Q-networks).

    The policy is ``pi_k = softmax(xi_k)`` with ``xi_k = sum_j w_j Q_j`` over the last ``M`` critics
    (SPEC Sec. 2). Every ``policy_update_interval`` environment steps the current critic is frozen
    and pushed on the stack; in between, the critic is trained by TD on the entropy-regularised
    target of the current policy (SPEC Sec. 5). Defaults are the paper's Classic-control column
    (App. H, Table 5; SPEC Sec. 8).

    :param policy: the policy model: ``"MlpPolicy"``, ``"CnnPolicy"`` (images, MinAtar grids),
        ``"MultiInputPolicy"`` (Dict observations) or a :class:`~staq_sb3.policies.StaQPolicy` subclass.
    :param env: the environment (Discrete actions); a registered id is made for you.
    :param learning_rate: Adam learning rate of the critic, or a schedule of the progress remaining.
    :param buffer_size: replay capacity (transitions).
    :param learning_starts: environment steps of uniform random actions before learning starts
        (not specified by the paper).
    :param batch_size: minibatch size of each gradient step.
    :param gamma: discount factor.
    :param train_freq: update the critic every ``train_freq`` steps (or ``(n, "episode")``).
    :param gradient_steps: gradient steps per rollout (``-1``: as many as environment steps).
    :param memory_size: ``M``, the number of Q-networks kept in the policy (>= 1; 1 removes the KL term).
    :param policy_update_interval: environment steps per iteration (one policy update each).
    :param kl_weight: ``eta``, the KL-divergence weight (>= 0).
    :param ent_weight_initial: scaled entropy weight ``tau_bar`` at step 0 (> 0).
    :param ent_weight_final: scaled entropy weight after ``ent_decay_steps`` (> 0).
    :param ent_decay_steps: environment steps of the linear decay of ``tau_bar`` (``tau = tau_bar / log n``).
    :param reward_scale: ``c``: the critic learns from ``c * r`` (reported returns are unscaled).
    :param epsilon: probability of a uniformly random action in the behaviour policy, in [0, 1].
    :param behavior: ``"epsilon_softmax"`` (sample ``pi``) or ``"epsilon_greedy"`` (``argmax xi``),
        mixed with uniform actions with probability ``epsilon``.
    :param target_agg: ``"mean"`` or ``"min"`` over the two target networks.
    :param target_update_interval: gradient steps between hard target updates (older <- newer <- online).
    :param weight_correction: True: the pushed network gets ``alpha / (1 - beta^M)`` (paper Eq. 13-14);
        False: ``alpha`` (vanilla finite-memory EPMD, Eq. 9).
    :param target_estimate: ``"sample"`` (one ``a' ~ pi``, as the paper) or ``"expected"`` (exact
        expectation over actions) for the soft value of the next state.
    :param max_grad_norm: gradient-norm clipping of the critic (``None``: no clipping, as the paper).
    :param overlap_acting: compute the stack's logits of each new observation on a worker thread while
        the critic takes its gradient step (the results are identical; a replay row whose logits are
        not ready is waited for). ``None``: on when the device is the CPU and there are >= 2 cores.
    :param overlap_targets: when a ``train()`` call takes several gradient steps, draw the next
        minibatch and compute its TD target (target networks and cached logits only, not the online
        critic) on the worker thread while the critic takes the current step, whenever the worker is
        idle. The same draws happen in the same order, so the results are identical. No prefetch
        crosses a target update. ``None``: as ``overlap_acting``.
    :param replay_buffer_class: a subclass of :class:`~staq_sb3.buffers.LogitsReplayBuffer` (default).
    :param replay_buffer_kwargs: keyword arguments of the replay buffer.
    :param optimize_memory_usage: SB3's memory-efficient replay buffer variant.
    :param stats_window_size: episodes averaged in the rollout logs.
    :param tensorboard_log: tensorboard log folder (``None``: no tensorboard).
    :param policy_kwargs: keyword arguments of the policy (``net_arch``, ``activation_fn``, ...).
    :param verbose: 0 silent, 1 info, 2 debug.
    :param seed: seed of the pseudo-random generators.
    :param device: ``"auto"``, ``"cpu"`` or ``"cuda"``.
    :param _init_setup_model: build the networks at construction.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: StaQPolicy
    replay_buffer: LogitsReplayBuffer | DictLogitsReplayBuffer
    actor: QStack
    _replay_buffer_base = LogitsCache

    @validated(STAQ_ARGUMENTS, staq_relations)
    def __init__(
        self,
        policy: str | type[StaQPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 50_000,
        learning_starts: int = 1000,
        batch_size: int = 256,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        memory_size: int = 300,
        policy_update_interval: int = 5000,
        kl_weight: float = 20.0,
        ent_weight_initial: float = 2.0,
        ent_weight_final: float = 0.4,
        ent_decay_steps: int = 500_000,
        reward_scale: float = 10.0,
        epsilon: float = 0.05,
        behavior: str = "epsilon_softmax",
        target_agg: str = "mean",
        target_update_interval: int = 200,
        weight_correction: bool = True,
        target_estimate: str = "sample",
        max_grad_norm: float | None = None,
        overlap_acting: bool | None = None,
        overlap_targets: bool | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if isinstance(env, str):
            check_atari_available(env)  # a clear message when ale-py is missing
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            1.0,  # SB3's polyak tau: StaQ's targets are hard copies
            gamma,
            train_freq,
            gradient_steps,
            action_noise=None,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            supported_action_spaces=None,  # checked in _setup_model, with a clearer message
            support_multi_env=True,
        )
        self.memory_size = memory_size
        self.policy_update_interval = policy_update_interval
        self.kl_weight = kl_weight
        self.ent_weight_initial = ent_weight_initial
        self.ent_weight_final = ent_weight_final
        self.ent_decay_steps = ent_decay_steps
        self.reward_scale = reward_scale
        self.epsilon = epsilon
        self.behavior = behavior
        self.target_agg = target_agg
        self.target_update_interval = target_update_interval
        self.weight_correction = weight_correction
        self.target_estimate = target_estimate
        self.max_grad_norm = max_grad_norm
        self.overlap_acting = overlap_acting
        self.overlap_targets = overlap_targets
        # Iteration bookkeeping (saved with the model)
        self._n_policy_updates = 0
        # Iteration k runs from _iteration_start to _next_policy_update; iteration 0 ends
        # policy_update_interval steps after learning starts (as many gradient steps as any other)
        self._iteration_start = 0
        self._next_policy_update = learning_starts + policy_update_interval
        # Logits of self._last_obs under the current policy, possibly still being computed by the
        # worker thread; recomputed when None (not saved)
        self._last_logits: th.Tensor | Future | None = None
        self._worker = Worker()  # overlap_acting / overlap_targets (staq_sb3.threads)
        # Since the last log dump, as device tensors: the critic loss summed, the minibatch mean of
        # Q(s, a) summed, the largest Q(s, a) of any minibatch; and the number of gradient steps
        self._loss_sum: th.Tensor | None = None
        self._q_sum: th.Tensor | None = None
        self._q_max: th.Tensor | None = None
        self._loss_count = 0
        if _init_setup_model:
            self._setup_model()

    # -- setup -------------------------------------------------------------------------------
    def _setup_model(self) -> None:
        check_discrete_action_space("StaQ", self.action_space, min_actions=2)
        # SB3's choice of buffer (Dict observations: DictReplayBuffer), with the logits cache
        buffer_class = DictLogitsReplayBuffer if isinstance(self.observation_space, spaces.Dict) else LogitsReplayBuffer
        if self.replay_buffer_class is None:
            self.replay_buffer_class = buffer_class
        elif not issubclass(self.replay_buffer_class, buffer_class):
            raise ValueError(
                f"replay_buffer_class={self.replay_buffer_class} is invalid: expected a subclass of "
                f"{buffer_class.__name__} for this observation space (it stores next-state logits)"
            )
        self.policy_kwargs = {**self.policy_kwargs, "memory_size": self.memory_size}
        super()._setup_model()
        self._create_aliases()
        self._ent_schedule = LinearSchedule(self.ent_weight_initial, self.ent_weight_final, 1.0)

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.q_net = self.policy.q_net
        self.q_net_targets = self.policy.q_net_targets

    # -- schedules ---------------------------------------------------------------------------
    @property
    def scaled_ent_weight(self) -> float:
        """``tau_bar_k`` of the current iteration k: linear from ``ent_weight_initial`` to
        ``ent_weight_final`` over ``ent_decay_steps`` environment steps, taken at the step iteration k
        started (so the critic's targets and the policy update of one iteration share one ``tau_k``)."""
        if self.ent_decay_steps == 0:
            return self.ent_weight_final
        return self._ent_schedule(1.0 - min(self._iteration_start / self.ent_decay_steps, 1.0))

    @property
    def ent_weight(self) -> float:
        """``tau_k = tau_bar_k / log(n)`` (SPEC Sec. 1)."""
        return entropy_weight(self.scaled_ent_weight, int(self.action_space.n))

    # -- acting ------------------------------------------------------------------------------
    def _behavior_actions(self, xi: th.Tensor) -> np.ndarray:
        """Actions of the behaviour policy (SPEC Sec. 4) for logits ``xi`` ``(n, n_actions)``."""
        if self.behavior == "epsilon_greedy" and len(self.actor) > 0:
            actions = xi.argmax(dim=1)
        elif self.behavior == "epsilon_greedy":  # iteration 0: xi = 0 ties everywhere, the greedy set is A
            actions = th.randint(int(self.action_space.n), (xi.shape[0],), device=xi.device)
        else:
            actions = th.multinomial(F.softmax(xi, dim=1), 1)[:, 0]
        actions_np = actions.cpu().numpy()
        explore = np.random.rand(len(actions_np)) < self.epsilon
        if explore.any():
            actions_np[explore] = np.random.randint(int(self.action_space.n), size=int(explore.sum()))
        return actions_np

    @th.no_grad()
    def _logits_of(self, obs: np.ndarray) -> th.Tensor:
        obs_tensor, _ = self.policy.obs_to_tensor(obs)
        return self.policy.logits(obs_tensor)

    def _acting_logits(self) -> th.Tensor:
        """``xi`` of ``self._last_obs``, ``(n_envs, n_actions)``: computed already, being computed, or now."""
        if isinstance(self._last_logits, Future):
            self._last_logits = self._last_logits.result()[0]
        if self._last_logits is None:
            assert self._last_obs is not None, "self._last_obs was not set"
            self._last_logits = self._logits_of(self._last_obs)  # type: ignore[arg-type]
        return self._last_logits

    def _sample_action(
        self, learning_starts: int, action_noise: Any = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.num_timesteps < learning_starts:
            actions = np.array([self.action_space.sample() for _ in range(n_envs)])
        else:
            actions = self._behavior_actions(self._acting_logits())
        return actions, actions

    def _next_state_logits(
        self, new_obs: np.ndarray, terminal: np.ndarray | None, ended: list[int]
    ) -> tuple[th.Tensor, th.Tensor]:
        """(``xi`` of ``new_obs``, to act on next; ``xi`` of the transitions' next states, to store).

        They differ only for the envs in ``ended``: after a reset, ``new_obs`` is the next episode's
        first observation, and the stored next state is the final observation ``terminal``.
        """
        if not ended:
            logits = self._logits_of(new_obs)
            return logits, logits
        if isinstance(new_obs, np.ndarray) and isinstance(terminal, np.ndarray):
            # one pass over the stack for both (acting reads every slot's weights once per pass)
            both = self._logits_of(np.concatenate([new_obs, terminal]))
            logits, final = both[: len(new_obs)], both[len(new_obs) :]
        else:  # dict observations
            logits, final = self._logits_of(new_obs), self._logits_of(terminal)  # type: ignore[arg-type]
        stored = logits.clone()
        stored[ended] = final
        return logits, stored

    def _worker_idle(self) -> bool:
        """No acting job of the worker is still running (a prefetched minibatch would queue behind it)."""
        return not (isinstance(self._last_logits, Future) and not self._last_logits.done())

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        assert isinstance(replay_buffer, LogitsCache)
        # xi of the next states: the logits of new_obs serve both the buffer and the next action
        ended = [i for i, done in enumerate(dones) if done and infos[i].get("terminal_observation") is not None]
        terminal = _stack_observations([infos[i]["terminal_observation"] for i in ended]) if ended else None
        if overlap_enabled(self.overlap_acting, self.device):
            # Runs while the critic trains; the next action and any read of this row wait for it
            future = self._worker.submit(self._next_state_logits, _copy_observations(new_obs), terminal, ended)
            self._last_logits = future
            replay_buffer.store_next_logits(lambda: future.result()[1])
        else:
            self._last_logits, stored = self._next_state_logits(new_obs, terminal, ended)  # type: ignore[arg-type]
            replay_buffer.store_next_logits(stored)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """``argmax xi`` if deterministic, else an action of the behaviour policy (with epsilon); as SB3's
        ``predict``, an unvectorised observation gives a 0-d array. A NaN or inf raises a ``ValueError``."""
        check_observation(observation)
        if deterministic:
            return self.policy.predict(observation, state, episode_start, deterministic=True)
        with th.no_grad():
            obs_tensor, vectorized = self.policy.obs_to_tensor(observation)
            actions = self._behavior_actions(self.policy.logits(obs_tensor))
        return (actions if vectorized else actions.squeeze(axis=0)), state

    # -- learning ----------------------------------------------------------------------------
    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        tau = self.ent_weight

        def minibatch() -> tuple[LogitsReplayBufferSamples, th.Tensor]:
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            with th.no_grad():
                y = self._td_target(data.next_observations, data.next_logits, data.rewards, data.dones, tau)
            return data, y

        overlap = overlap_enabled(self.overlap_targets, self.device)
        loss_sum = th.zeros((), device=self.device)
        q_sum = th.zeros((), device=self.device)
        q_max = th.full((), -math.inf, device=self.device)
        prefetched: Future | None = None
        for step in range(gradient_steps):
            # Minibatches are drawn one after the other, on whichever thread: the same draws as sequentially
            data, y = prefetched.result() if prefetched is not None else minibatch()
            prefetched = None
            targets_change = (self._n_updates + 1) % self.target_update_interval == 0
            if overlap and step + 1 < gradient_steps and not targets_change and self._worker_idle():
                prefetched = self._worker.submit(minibatch)  # the next target, beside this step
            q = self.q_net(data.observations).gather(1, data.actions.long())
            loss = F.mse_loss(q, y)
            loss_sum += loss.detach()
            q_seen = q.detach()
            q_sum += q_seen.mean()
            q_max = th.maximum(q_max, q_seen.max())
            self.policy.optimizer.zero_grad()
            loss.backward()
            if self.max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(self.q_net.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            self._n_updates += 1
            if targets_change:
                self._update_targets()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        # Accumulated on the device: read back once per log dump, not once per step (no GPU sync)
        self._loss_sum = loss_sum if self._loss_sum is None else self._loss_sum + loss_sum
        self._q_sum = q_sum if self._q_sum is None else self._q_sum + q_sum
        self._q_max = q_max if self._q_max is None else th.maximum(self._q_max, q_max)
        self._loss_count += gradient_steps
        if self.num_timesteps >= self._next_policy_update:
            self._policy_update()

    def _td_target(
        self, next_obs: th.Tensor, next_logits: th.Tensor, rewards: th.Tensor, dones: th.Tensor, tau: float
    ) -> th.Tensor:
        """``y = c r + gamma (1 - done) V(s')`` with the soft value of ``pi_k`` (SPEC Sec. 5), ``(batch, 1)``."""
        q_targets = self.q_net_targets.q_values(self.policy.features(next_obs))  # (2, batch, n_actions)
        q_next = q_targets.mean(dim=0) if self.target_agg == "mean" else q_targets.min(dim=0).values
        log_pi = F.log_softmax(next_logits, dim=1)
        soft_q = q_next - tau * log_pi  # Q(s', a') - tau log pi(a'|s')
        if self.target_estimate == "sample":
            next_actions = th.multinomial(log_pi.exp(), 1)
            v_next = soft_q.gather(1, next_actions)  # one sample a' ~ pi_k (the paper)
        else:
            v_next = (log_pi.exp() * soft_q).sum(dim=1, keepdim=True)  # exact expectation
        return self.reward_scale * rewards + self.gamma * (1.0 - dones) * v_next

    def _update_targets(self) -> None:
        """Hard update of the twin targets: the older takes the newer, the newer takes the online critic.

        The targets are a ring of two: pushing the online critic overwrites the older snapshot.
        """
        self.q_net_targets.push(self.q_net)

    @th.no_grad()
    def _policy_update(self) -> None:
        """End of iteration k: push the critic on the stack and update every cached logit (SPEC Sec. 2, 7)."""
        self._join_acting()  # the worker thread must not read the stack while it changes
        tau_bar, tau = self.scaled_ent_weight, self.ent_weight  # this iteration's, before it ends
        update = policy_update(
            self.actor.weights,
            tau=tau,
            eta=self.kl_weight,
            memory_size=self.memory_size,
            weight_correction=self.weight_correction,
        )
        self.q_net.set_training_mode(False)
        evicted_slot = self.actor.oldest_slot if update.evicts else None
        rows = self._diagnostic_rows()
        logits_before = self.replay_buffer.next_logits[rows].clone()

        def q_evicted(obs: th.Tensor) -> th.Tensor:
            assert evicted_slot is not None
            return self.actor.slot_q_values(evicted_slot, self.policy.features(obs))

        self.replay_buffer.refresh_logits(update, self.q_net, q_evicted, env=self._vec_normalize_env)
        self.actor.apply_policy_update(update, self.q_net)
        self._last_logits = None
        self._n_policy_updates += 1
        self._iteration_start = self.num_timesteps
        while self._next_policy_update <= self.num_timesteps:
            self._next_policy_update += self.policy_update_interval

        logits_after = self.replay_buffer.next_logits[rows]
        log_p_new = F.log_softmax(logits_after, dim=-1)
        log_p_old = F.log_softmax(logits_before, dim=-1)
        kl = (log_p_new.exp() * (log_p_new - log_p_old)).sum(-1).mean()
        entropy = -(log_p_new.exp() * log_p_new).sum(-1).mean()
        _, beta = mirror_descent_coefficients(tau, self.kl_weight)
        self.logger.record("train/policy_updates", self._n_policy_updates)
        self.logger.record("train/stack_size", len(self.actor))
        self.logger.record("train/tau", tau)
        self.logger.record("train/scaled_ent_weight", tau_bar)
        self.logger.record("train/beta", beta)
        self.logger.record("train/policy_entropy", float(entropy))
        self.logger.record("train/kl", float(kl))

    def _diagnostic_rows(self, n: int = 1024) -> tuple[th.Tensor, th.Tensor]:
        """A replay batch (row, env) of stored next states on which the KL and entropy are logged."""
        size, n_envs = self.replay_buffer.size(), self.replay_buffer.n_envs
        rows = np.random.randint(0, size, n), np.random.randint(0, n_envs, n)
        return th.as_tensor(rows[0], device=self.device), th.as_tensor(rows[1], device=self.device)

    def dump_logs(self) -> None:
        """SB3's ``dump_logs``, with, since the previous dump: ``train/loss`` the mean critic loss,
        ``train/q_mean`` the mean of ``Q(s, a)`` over the minibatches, ``train/q_max`` the largest ``Q(s, a)``
        in any of them (an overestimating critic shows there first)."""
        if self._loss_sum is not None and self._loss_count > 0:
            self.logger.record("train/loss", float(self._loss_sum) / self._loss_count)
            if self._q_sum is not None and self._q_max is not None:
                self.logger.record("train/q_mean", float(self._q_sum) / self._loss_count)
                self.logger.record("train/q_max", float(self._q_max))
        self._loss_sum, self._q_sum, self._q_max, self._loss_count = None, None, None, 0
        super().dump_logs()

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> Any:
        if reset_num_timesteps:
            # iterations count from step 0 again
            self._iteration_start = 0
            self._next_policy_update = self.learning_starts + self.policy_update_interval
        self._last_logits = None  # the environment may be reset
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    def learn(
        self: SelfStaQ,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "StaQ",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfStaQ:
        # The worker thread and the main thread's intra-op threads share the cores (staq_sb3.threads)
        beside_worker = overlap_enabled(self.overlap_acting, self.device) or overlap_enabled(
            self.overlap_targets, self.device
        )
        try:
            with threads_beside_worker(beside_worker):
                return super().learn(
                    total_timesteps=total_timesteps,
                    callback=callback,
                    log_interval=log_interval,
                    tb_log_name=tb_log_name,
                    reset_num_timesteps=reset_num_timesteps,
                    progress_bar=progress_bar,
                )
        finally:
            self._join_acting()

    def _join_acting(self) -> None:
        """Wait for the worker thread's forward pass (and store its pending logits), so that nothing reads the
        stack while a policy update changes it, after ``learn()`` returns, or while the model is pickled."""
        if isinstance(self._last_logits, Future):
            self._last_logits = self._last_logits.result()[0]
        if self.replay_buffer is not None:
            self.replay_buffer.resolve_pending()

    def __getstate__(self) -> dict[str, Any]:
        # A pending result cannot be pickled (copy.deepcopy, pickle.dumps); the worker copies as a new one
        self._join_acting()
        return self.__dict__.copy()

    # -- saving ------------------------------------------------------------------------------
    def load_replay_buffer(self, path: str | pathlib.Path | Any, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer`` after checking that the buffer fits (:class:`~staq_sb3.guards.DataGuards`);
        the cached logits move to this model's device."""
        super().load_replay_buffer(path, truncate_last_traj)
        self.replay_buffer.next_logits = self.replay_buffer.next_logits.to(self.device)

    def _excluded_save_params(self) -> list[str]:
        excluded = ["actor", "q_net", "q_net_targets", "_last_logits", "_worker", "_ent_schedule"]
        excluded += ["_loss_sum", "_q_sum", "_q_max", "_loss_count"]
        return [*super()._excluded_save_params(), *excluded]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    @classmethod
    def load(cls: type[SelfStaQ], path: str | pathlib.Path | Any, env: GymEnv | None = None, **kwargs: Any) -> SelfStaQ:  # type: ignore[override]
        """Load a StaQ model saved with :meth:`save`; a file that is not a StaQ model raises ``ValueError``."""
        if isinstance(path, (str, pathlib.Path)):
            _check_staq_save_file(path)
        model = super().load(path, env=env, **kwargs)
        model._last_logits, model._loss_sum, model._q_sum, model._q_max = None, None, None, None
        return model


def _stack_observations(observations: list[Any]) -> np.ndarray | dict[str, np.ndarray]:
    """``np.stack`` of observations, key by key for Dict observations."""
    if isinstance(observations[0], dict):
        return {key: np.stack([obs[key] for obs in observations]) for key in observations[0]}
    return np.stack(observations)


def _copy_observations(obs: np.ndarray | dict[str, np.ndarray]) -> np.ndarray | dict[str, np.ndarray]:
    """A copy of a batch of observations (a dict of arrays for Dict observations)."""
    return {key: np.array(value) for key, value in obs.items()} if isinstance(obs, dict) else np.array(obs)


def _check_staq_save_file(path: str | pathlib.Path) -> None:
    path = pathlib.Path(path)
    if not path.exists() and path.with_suffix(".zip").exists():
        path = path.with_suffix(".zip")
    if not path.exists():
        raise FileNotFoundError(f"no StaQ model at {path}")
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path} is not a StaQ model (not an SB3 save file: {error})") from error
    missing = [key for key in ("memory_size", "policy_update_interval", "kl_weight") if key not in data]
    if missing:
        raise ValueError(f"{path} is an SB3 save file but not a StaQ model (missing {missing})")
