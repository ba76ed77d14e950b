"""StaQ: finite-memory entropy-regularised policy mirror descent with a stack of Q-networks (paper Alg. 1)."""

from __future__ import annotations

import pathlib
import warnings
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, RolloutReturn, Schedule, TrainFrequencyUnit
from stable_baselines3.common.utils import LinearSchedule

from staq_sb3.buffers import DictLogitsReplayBuffer, LogitsCache, LogitsReplayBuffer, LogitsReplayBufferSamples
from staq_sb3.cache import CacheUpkeep
from staq_sb3.envs import check_atari_available
from staq_sb3.epmd import entropy_weight
from staq_sb3.guards import (
    DataGuards,
    ObservationStatistics,
    check_observation,
)
from staq_sb3.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, StaQPolicy
from staq_sb3.stacked import QStack, TwinTargets
from staq_sb3.threads import WorkerScheduling, deferred_interrupts, overlap_enabled, stack_observations
from staq_sb3.validation import (
    STAQ_ARGUMENTS,
    check_discrete_action_space,
    check_mirror_descent_weights,
    staq_relations,
    validated,
)

SelfStaQ = TypeVar("SelfStaQ", bound="StaQ")

TARGET_AGGREGATES = {"mean": lambda q: q.mean(dim=0), "min": lambda q: q.min(dim=0).values}
"""How the TD target combines the two target networks' Q-values ``(2, batch, n_actions)`` (SPEC Sec. 5)."""


def sample_actions(probs: th.Tensor, u: th.Tensor) -> th.Tensor:
    """One action per row of ``probs`` ``(batch, n)`` by the inverse CDF of uniforms ``u`` ``(batch, 1)``: ``(batch, 1)``."""
    return (probs.cumsum(dim=1) < u).sum(dim=1, keepdim=True).clamp_(max=probs.shape[1] - 1)


class _CriticLog:
    """The critic's loss and ``Q(s, a)`` since the last log dump, accumulated on the device (one read per dump)."""

    def __init__(self) -> None:
        self.loss: th.Tensor | None = None
        self.q_sum: th.Tensor | None = None
        self.q_max: th.Tensor | None = None
        self.steps = 0

    def add(self, loss: th.Tensor, q: th.Tensor) -> None:
        loss, q = loss.detach(), q.detach()
        self.loss = loss if self.loss is None else self.loss + loss
        self.q_sum = q.mean() if self.q_sum is None else self.q_sum + q.mean()
        self.q_max = q.max() if self.q_max is None else th.maximum(self.q_max, q.max())
        self.steps += 1

    def record(self, logger: Any) -> None:
        """``train/loss`` (mean), ``train/q_mean`` (mean of the minibatch means), ``train/q_max``; then reset."""
        if self.steps > 0 and self.loss is not None and self.q_sum is not None and self.q_max is not None:
            logger.record("train/loss", float(self.loss) / self.steps)
            logger.record("train/q_mean", float(self.q_sum) / self.steps)
            logger.record("train/q_max", float(self.q_max))
        self.__init__()  # type: ignore[misc]


class StaQ(WorkerScheduling, CacheUpkeep, DataGuards, OffPolicyAlgorithm):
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
    :param gradient_steps: gradient steps per rollout (``-1``: as many as environment steps; 0: none).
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
    :param stack_dtype: ``"float32"`` (default), ``"float16"`` or ``"bfloat16"``: what the policy's stored
        networks are kept in (rounded once at their push, evaluated in float32); the critic, its targets and
        the cached logits stay float32.
    :param max_grad_norm: gradient-norm clipping of the critic (``None``: no clipping, as the paper).
    :param overlap_acting: compute the stack's logits of each new observation on a worker thread while
        the critic takes its gradient step (the results are identical; a replay row whose logits are
        not ready is waited for). ``None``: on the CPU with >= 2 cores, used where timing shows it makes
        ``learn()`` faster on this machine (:class:`~staq_sb3.threads.OverlapTuner`); elsewhere off.
    :param overlap_targets: when a ``train()`` call takes several gradient steps, gather the next
        minibatch and compute its TD target (target networks and cached logits only, not the online
        critic) on the worker thread while the critic takes the current step, whenever the worker is
        idle. The randomness is drawn in one order either way, so the results are identical. No prefetch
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
    twin_targets: TwinTargets
    _replay_buffer_base = LogitsCache
    _rules = STAQ_ARGUMENTS
    _save_keys = ("memory_size", "policy_update_interval", "kl_weight")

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
        stack_dtype: str = "float32",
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
        self.stack_dtype = stack_dtype
        self.max_grad_norm = max_grad_norm
        self.overlap_acting = overlap_acting
        self.overlap_targets = overlap_targets
        # Iterations (saved with the model): iteration k runs from _iteration_start to _next_policy_update;
        # iteration 0 ends policy_update_interval steps after learning starts (as many gradient steps as any other)
        self._n_policy_updates = 0
        self._iteration_start = 0
        self._next_policy_update = learning_starts + policy_update_interval
        self._cache_statistics: ObservationStatistics = None  # what the cached logits were computed under
        self._new_worker_state()  # the acting pipeline, its worker thread and its auto setting (not saved)
        self._critic_log = _CriticLog()  # since the last log dump (not saved)
        if _init_setup_model:
            self._setup_model()

    # -- setup -------------------------------------------------------------------------------------------
    @property
    def _reward_scale(self) -> float:
        return self.reward_scale

    def _setup_model(self) -> None:
        check_discrete_action_space("StaQ", self.action_space, min_actions=2)
        used = (
            [self.ent_weight_final] if self.ent_decay_steps == 0 else [self.ent_weight_initial, self.ent_weight_final]
        )
        check_mirror_descent_weights(
            self.kl_weight,
            min(used),
            int(self.action_space.n),
            self.memory_size,
            self.weight_correction,
            "ent_weight_final" if min(used) == self.ent_weight_final else "ent_weight_initial",
        )
        # SB3's choice of buffer (Dict observations: DictReplayBuffer), with the logits cache
        buffer_class = DictLogitsReplayBuffer if isinstance(self.observation_space, spaces.Dict) else LogitsReplayBuffer
        if self.replay_buffer_class is None:
            self.replay_buffer_class = buffer_class
        elif not issubclass(self.replay_buffer_class, buffer_class):
            raise ValueError(
                f"replay_buffer_class={self.replay_buffer_class} is invalid: expected a subclass of "
                f"{buffer_class.__name__} for this observation space (it stores next-state logits)"
            )
        self.policy_kwargs = {**self.policy_kwargs, "memory_size": self.memory_size, "stack_dtype": self.stack_dtype}
        super()._setup_model()
        self._create_aliases()

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.q_net = self.policy.q_net
        self.twin_targets = self.policy.twin_targets

    # -- schedules ---------------------------------------------------------------------------------------
    @property
    def scaled_ent_weight(self) -> float:
        """``tau_bar_k`` of the current iteration k: linear from ``ent_weight_initial`` to ``ent_weight_final``
        over ``ent_decay_steps`` environment steps, taken at the step iteration k started (so the critic's
        targets and the policy update of one iteration share one ``tau_k``)."""
        if self.ent_decay_steps == 0:
            return self.ent_weight_final
        schedule = LinearSchedule(self.ent_weight_initial, self.ent_weight_final, 1.0)
        return schedule(1.0 - min(self._iteration_start / self.ent_decay_steps, 1.0))

    @property
    def ent_weight(self) -> float:
        """``tau_k = tau_bar_k / log(n)`` (SPEC Sec. 1)."""
        return entropy_weight(self.scaled_ent_weight, int(self.action_space.n))

    # -- acting (SPEC Sec. 4) ----------------------------------------------------------------------------
    @th.no_grad()
    def _logits_of(self, obs: np.ndarray | dict[str, np.ndarray]) -> th.Tensor:
        return self.policy.logits(self.policy.obs_to_tensor(obs)[0])

    def _behavior_actions(self, xi: th.Tensor) -> np.ndarray:
        """Actions of the behaviour policy for logits ``xi`` ``(n, n_actions)``."""
        n = int(self.action_space.n)
        if self.behavior == "epsilon_softmax":
            actions = th.multinomial(F.softmax(xi, dim=1), 1)[:, 0]
        elif self.behavior == "epsilon_greedy" and len(self.actor) > 0:
            actions = xi.argmax(dim=1)
        elif self.behavior == "epsilon_greedy":  # iteration 0: xi = 0 ties everywhere, the greedy set is A
            actions = th.randint(n, (xi.shape[0],), device=xi.device)
        else:
            raise ValueError(f"behavior={self.behavior!r} is invalid")
        actions_np = actions.cpu().numpy()
        explore = np.random.rand(len(actions_np)) < self.epsilon
        if explore.any():
            actions_np[explore] = np.random.randint(n, size=int(explore.sum()))
        return actions_np

    def _sample_action(
        self, learning_starts: int, action_noise: Any = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.num_timesteps < learning_starts:
            actions = np.array([self.action_space.sample() for _ in range(n_envs)])
        else:
            actions = self._behavior_actions(self._acting.acting_logits(self._logits_of, self._last_obs))
        return actions, actions

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        assert isinstance(replay_buffer, LogitsCache)
        # stale until its logits are written: an interrupt between the add and the submission leaves no zeros
        replay_buffer.stale_rows.add(replay_buffer.pos)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        # xi of the next states: the logits of new_obs serve both the buffer and the next action
        ended = [i for i, done in enumerate(dones) if done and infos[i].get("terminal_observation") is not None]
        terminal = stack_observations([infos[i]["terminal_observation"] for i in ended]) if ended else None
        overlap = overlap_enabled(self.overlap_acting, self.device, self._tuner)
        self._acting.submit(self._logits_of, new_obs, terminal, ended, replay_buffer, overlap)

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

    # -- policy evaluation: the critic (paper Alg. 1, SPEC Sec. 5) ---------------------------------------
    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        for data, y in self._minibatches(gradient_steps, batch_size, self.ent_weight):  # sample, TD target
            q = self.q_net(data.observations).gather(1, data.actions.long())  # Q(s, a)
            loss = F.mse_loss(q, y)
            self.policy.optimizer.zero_grad()
            loss.backward()
            if self.max_grad_norm is not None:
                th.nn.utils.clip_grad_norm_(self.q_net.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            self._n_updates += 1
            if self._n_updates % self.target_update_interval == 0:
                self.twin_targets.update(self.q_net)  # hard: the older takes the newer, the newer the critic
            self._critic_log.add(loss, q)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def _minibatches(self, n: int, batch_size: int, tau: float) -> Any:
        """``n`` minibatches and their TD targets (the acting pipeline gathers them, ahead where it may)."""
        buffer, env = self.replay_buffer, self._vec_normalize_env
        self._repair_rows()  # rows whose logits an interrupt left uncomputed
        cached = self._cache_is_current()  # else xi(s') from the stack itself
        start = self._n_updates

        def draw() -> tuple[tuple[np.ndarray, np.ndarray], th.Tensor | None]:
            rows = buffer.draw(batch_size)
            u = th.rand(batch_size, 1, device=self.device) if self.target_estimate == "sample" else None
            return rows, u

        @th.no_grad()
        def compute(draws: tuple[tuple[np.ndarray, np.ndarray], th.Tensor | None]) -> tuple[Any, th.Tensor]:
            (batch_inds, env_indices), u = draws
            data = buffer.samples_at(batch_inds, env_indices, env=env)
            next_logits = data.next_logits if cached else self.policy.logits(data.next_observations)
            return data, self._td_target(data, next_logits, tau, u)

        overlap = overlap_enabled(self.overlap_targets, self.device, self._tuner)
        return self._acting.minibatches(
            n, draw, compute, lambda step: overlap and (start + step + 1) % self.target_update_interval != 0
        )

    def _td_target(
        self, data: LogitsReplayBufferSamples, next_logits: th.Tensor, tau: float, u: th.Tensor | None
    ) -> th.Tensor:
        """``y = c r + gamma (1 - done) V(s')`` with the soft value of ``pi_k`` (SPEC Sec. 5), ``(batch, 1)``.

        :param next_logits: ``xi_k(s')`` ``(batch, n_actions)``.
        :param u: uniforms ``(batch, 1)`` for the one-sample estimate ``a' ~ pi_k`` (the paper); None: the exact
            expectation over actions.
        """
        q_next = TARGET_AGGREGATES[self.target_agg](self.twin_targets(self.policy.preprocess(data.next_observations)))
        log_pi = F.log_softmax(next_logits, dim=1)
        soft_q = q_next - tau * log_pi  # Q(s', a') - tau log pi(a'|s')
        if u is not None:
            v_next = soft_q.gather(1, sample_actions(log_pi.exp(), u))  # one sample a' ~ pi_k
        else:
            v_next = (log_pi.exp() * soft_q).sum(dim=1, keepdim=True)  # E_{a' ~ pi_k}
        return self.reward_scale * data.rewards + self.gamma * (1.0 - data.dones) * v_next

    # -- the policy update (paper Alg. 1, SPEC Sec. 2 and 7) ---------------------------------------------
    def collect_rollouts(self, *args: Any, **kwargs: Any) -> RolloutReturn:
        # An iteration ends after its last gradient step and before the next action
        self._end_iteration_if_due()
        return super().collect_rollouts(*args, **kwargs)

    def _end_iteration_if_due(self) -> None:
        if self.num_timesteps >= self._next_policy_update and self.num_timesteps > self.learning_starts:
            self._policy_update()

    @th.no_grad()
    def _policy_update(self) -> None:
        """End of iteration k: plan the EPMD step (M = the stack's capacity), refresh the cache with it, apply it
        to the stack. Atomic: an interrupt or an error before the commit leaves stack and cache as they were."""
        self._acting.join()  # the worker must not read the stack while it changes
        self._repair_rows()
        self._tuner.interrupt()  # this step is not a typical one to time
        tau_bar, tau = self.scaled_ent_weight, self.ent_weight  # this iteration's, before it ends
        plan = self.actor.plan(tau=tau, eta=self.kl_weight, weight_correction=self.weight_correction)
        staged = self.actor.stage(self.q_net)  # Q^k as the stack will hold it
        incremental = self._cache_is_current()
        rows = self._diagnostic_rows()
        before = self.replay_buffer.next_logits[rows] if incremental and rows is not None else None
        logits = None
        if incremental:
            oldest = self.actor.oldest_slot if plan.evicts else 0
            logits = self.replay_buffer.refreshed_logits(
                plan,
                lambda obs: self.actor.staged_q_values(staged, self.policy.preprocess(obs)),
                lambda obs: self.actor.slot_q_values(oldest, self.policy.preprocess(obs)),
                env=self._vec_normalize_env,
            )
        with deferred_interrupts():  # the commit: in-place copies and assignments, never half done
            self.actor.commit(staged, plan.new_weight, plan.scale)
            if logits is not None:
                self.replay_buffer.next_logits = logits
            self._acting.forget()
            self._n_policy_updates += 1
            self._iteration_start = self.num_timesteps
            while self._next_policy_update <= self.num_timesteps:
                self._next_policy_update += self.policy_update_interval
        if not incremental:
            self._rebuild_cache()
        self.logger.record("train/policy_updates", self._n_policy_updates)
        self.logger.record("train/stack_size", len(self.actor))
        self.logger.record("train/tau", plan.tau)
        self.logger.record("train/scaled_ent_weight", tau_bar)
        self.logger.record("train/beta", plan.scale)
        if before is not None:
            log_p_new = F.log_softmax(self.replay_buffer.next_logits[rows], dim=-1)
            log_p_old = F.log_softmax(before, dim=-1)
            self.logger.record("train/kl", float((log_p_new.exp() * (log_p_new - log_p_old)).sum(-1).mean()))
            self.logger.record("train/policy_entropy", float(-(log_p_new.exp() * log_p_new).sum(-1).mean()))

    def _diagnostic_rows(self, n: int = 1024) -> tuple[th.Tensor, th.Tensor] | None:
        """A replay batch (row, env) of stored next states on which the KL and entropy are logged (None: empty)."""
        size, n_envs = self.replay_buffer.size(), self.replay_buffer.n_envs
        if size == 0:  # e.g. a model loaded without its buffer, on the step an update is due
            return None
        rows = np.random.randint(0, size, n), np.random.randint(0, n_envs, n)
        return th.as_tensor(rows[0], device=self.device), th.as_tensor(rows[1], device=self.device)

    def dump_logs(self) -> None:
        """SB3's ``dump_logs``, with, since the previous dump: ``train/loss`` the mean critic loss,
        ``train/q_mean`` the mean of ``Q(s, a)`` over the minibatches, ``train/q_max`` the largest ``Q(s, a)``
        in any of them (an overestimating critic shows there first)."""
        self._critic_log.record(self.logger)
        super().dump_logs()

    # -- learning ----------------------------------------------------------------------------------------
    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> Any:
        if reset_num_timesteps:  # iterations count from step 0 again
            self._iteration_start = 0
            self._next_policy_update = self.learning_starts + self.policy_update_interval
        start = 0 if reset_num_timesteps else self.num_timesteps
        end = start + total_timesteps
        if self.train_freq.unit == TrainFrequencyUnit.STEP:  # learn() stops after the rollout that reaches end
            per_rollout = self.n_envs * self.train_freq.frequency
            end = start + -(-total_timesteps // per_rollout) * per_rollout
        if self._n_policy_updates == 0 and end < self._next_policy_update:
            warnings.warn(
                f"StaQ: learn({total_timesteps}) ends at step {end}, before the first policy update (step "
                f"{self._next_policy_update} = learning_starts={self.learning_starts} + policy_update_interval="
                f"{self.policy_update_interval}): the policy stays uniform. Give a budget above "
                f"{self._next_policy_update}, or a shorter policy_update_interval",
                UserWarning,
                stacklevel=5,  # the caller of StaQ.learn (through WorkerScheduling's and SB3's learn)
            )
        self._acting.forget()  # the environment may be reset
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
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        # the final policy update comes before the user's callbacks see the end of training
        return super()._init_callback(_with_final_update(callback), progress_bar)

    # -- saving ------------------------------------------------------------------------------------------
    def _checkpoint_state(self) -> dict[str, Any]:
        """What a :class:`~staq_sb3.resume.ResumableCheckpoint` keeps beyond the save file and the replay buffer:
        the acting logits of the last observation (recomputing them alone could round otherwise than the batch
        they were computed in) and the critic's log accumulators since the last dump."""
        return {"acting_logits": self._acting.held(), "critic_log": dict(vars(self._critic_log))}

    def _restore_checkpoint_state(self, state: dict[str, Any]) -> None:
        logits = state["acting_logits"]
        self._acting.hold(None if logits is None else logits.to(self.device))
        vars(self._critic_log).update(state["critic_log"])

    def _excluded_save_params(self) -> list[str]:
        excluded = ["actor", "q_net", "twin_targets", "_critic_log", "_cache_statistics"]
        return [*super()._excluded_save_params(), *excluded]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []

    @classmethod
    def load(cls: type[SelfStaQ], path: str | pathlib.Path | Any, env: GymEnv | None = None, **kwargs: Any) -> SelfStaQ:  # type: ignore[override]
        """SB3's ``load`` (:meth:`DataGuards.load <staq_sb3.guards.DataGuards.load>`: the file and every keyword
        override checked first); the loaded model's replay cache is rebuilt at its next ``learn()`` if needed."""
        model = super().load(path, env=env, **kwargs)  # with a new acting pipeline (WorkerScheduling)
        model._critic_log, model._cache_statistics = _CriticLog(), None
        return model


class _FinalPolicyUpdate(BaseCallback):
    """A budget that ends on an iteration's last step ends that iteration: its policy update is applied before
    the user's callbacks see the end of training (a model saved at ``on_training_end`` is the returned one)."""

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        self.model._end_iteration_if_due()


def _with_final_update(callback: MaybeCallback) -> CallbackList:
    if isinstance(callback, list):
        callback = CallbackList(callback)
    if not isinstance(callback, BaseCallback):
        callback = ConvertCallback(callback)
    return CallbackList([_FinalPolicyUpdate(), callback])
