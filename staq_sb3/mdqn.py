"""Munchausen-DQN (M-DQN) for Stable-Baselines3.

Paper: Vieillard, Pietquin, Geist, "Munchausen Reinforcement Learning", NeurIPS 2020,
https://arxiv.org/abs/2007.14430

M-DQN is DQN with two changes to the regression target, both read off the target network q̄
through its softmax policy pi̅ = softmax(q̄ / tau):

* the bootstrap uses the soft (entropy-regularised) value of the next state instead of the max;
* the reward is augmented with the scaled, clipped log-probability of the action actually taken
  (the "Munchausen" bonus), which implicitly adds a KL regulariser between consecutive policies.

Everything else (networks, epsilon-greedy exploration, target sync, replay, save/load) is SB3's DQN.
"""

import warnings
from typing import Any, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.dqn import DQN
from stable_baselines3.dqn.policies import DQNPolicy
from torch.nn import functional as F

from staq_sb3.guards import DataGuards
from staq_sb3.validation import MDQN_ARGUMENTS, check_discrete_action_space, validated

SelfMDQN = TypeVar("SelfMDQN", bound="MDQN")


def scaled_log_policy(q_values: th.Tensor, tau: float) -> th.Tensor:
    """
    ``tau * log softmax(q / tau)`` along the action dimension, computed stably.

    Uses the log-sum-exp trick of the M-DQN paper (Appendix, "M-DQN" algorithm):
    ``tau * log pi(a|s) = q(s,a) - max_b q(s,b) - tau * logsumexp_b((q(s,b) - max_c q(s,c)) / tau)``.

    :param q_values: Q-values, shape ``(batch_size, n_actions)``
    :param tau: entropy temperature (> 0)
    :return: ``tau * log pi``, shape ``(batch_size, n_actions)``, every entry <= 0
    """
    advantages = q_values - q_values.max(dim=1, keepdim=True).values
    return advantages - tau * th.logsumexp(advantages / tau, dim=1, keepdim=True)


def policy_entropy(q_values: th.Tensor, tau: float) -> th.Tensor:
    """
    Entropy (in nats) of the softmax policy ``pi = softmax(q / tau)``.

    :param q_values: Q-values, shape ``(batch_size, n_actions)``
    :param tau: entropy temperature (> 0)
    :return: ``-sum_a pi(a|s) log pi(a|s)``, shape ``(batch_size,)``
    """
    log_pi = scaled_log_policy(q_values, tau) / tau
    return -(log_pi.exp() * log_pi).sum(dim=1)


def munchausen_bonus(
    q_curr_target: th.Tensor,
    actions: th.Tensor,
    tau: float,
    alpha: float,
    l0: float,
) -> th.Tensor:
    """
    The Munchausen reward bonus ``alpha * clip(tau * log pi̅(a_t|s_t), l0, 0)``.

    :param q_curr_target: target-network Q-values at ``s_t``, shape ``(batch_size, n_actions)``
    :param actions: actions taken, integer tensor of shape ``(batch_size, 1)``
    :param tau: entropy temperature (> 0)
    :param alpha: Munchausen scaling term (>= 0)
    :param l0: lower clipping value of the log-policy (<= 0)
    :return: the bonus added to the reward, shape ``(batch_size, 1)``, in ``[alpha * l0, 0]``
    """
    tau_log_pi_taken = scaled_log_policy(q_curr_target, tau).gather(1, actions.long())
    return alpha * th.clamp(tau_log_pi_taken, min=l0, max=0.0)


def munchausen_target(
    q_next_target: th.Tensor,
    q_curr_target: th.Tensor,
    actions: th.Tensor,
    rewards: th.Tensor,
    dones: th.Tensor,
    gamma: float | th.Tensor,
    tau: float,
    alpha: float,
    l0: float,
) -> th.Tensor:
    """
    The M-DQN regression target (Vieillard et al. 2020, Eq. 2 / their "M-DQN" algorithm).

    With the target network q̄ and its softmax policy pi̅ = softmax(q̄ / tau)::

        y = r + alpha * clip(tau * log pi̅(a_t|s_t), l0, 0)
              + gamma * (1 - done) * sum_a' pi̅(a'|s_{t+1}) * (q̄(s_{t+1}, a') - tau * log pi̅(a'|s_{t+1}))

    where ``tau * log pi̅`` is computed with the log-sum-exp trick (see :func:`scaled_log_policy`).
    With ``alpha = 0`` and ``tau -> 0`` this is DQN's ``r + gamma * (1 - done) * max_a' q̄(s_{t+1}, a')``.

    :param q_next_target: target-network Q-values at ``s_{t+1}``, shape ``(batch_size, n_actions)``
    :param q_curr_target: target-network Q-values at ``s_t``, shape ``(batch_size, n_actions)``
    :param actions: actions taken at ``s_t``, integer tensor of shape ``(batch_size, 1)``
    :param rewards: rewards, shape ``(batch_size, 1)``
    :param dones: 1.0 where ``s_{t+1}`` is terminal (termination only, not time-out), shape ``(batch_size, 1)``
    :param gamma: discount factor, a float or a ``(batch_size, 1)`` tensor (n-step discounts)
    :param tau: entropy temperature (> 0)
    :param alpha: Munchausen scaling term (>= 0)
    :param l0: lower clipping value of the log-policy (<= 0)
    :return: targets, shape ``(batch_size, 1)``
    """
    # Munchausen term: alpha * clip(tau * log pi̅(a_t|s_t), l0, 0)
    bonus = munchausen_bonus(q_curr_target, actions, tau, alpha, l0)
    # Soft value of the next state: sum_a' pi̅(a'|s') (q̄(s',a') - tau * log pi̅(a'|s'))
    tau_log_pi_next = scaled_log_policy(q_next_target, tau)
    pi_next = F.softmax(q_next_target / tau, dim=1)
    soft_next_value = (pi_next * (q_next_target - tau_log_pi_next)).sum(dim=1, keepdim=True)
    # Eq. 2: soft Bellman target with the Munchausen-augmented reward
    return rewards + bonus + gamma * (1.0 - dones) * soft_next_value


class MDQN(DataGuards, DQN):
    """
    Munchausen Deep Q-Network (M-DQN)

    Paper: https://arxiv.org/abs/2007.14430 (Vieillard, Pietquin, Geist, NeurIPS 2020).
    The networks, exploration, target update and replay are those of SB3's DQN; only the regression
    target changes (see :func:`munchausen_target`). The paper's defaults are ``temperature=0.03``,
    ``alpha=0.9`` and ``l0=-1``; the StaQ paper (Table 8) uses ``alpha=1.0`` on classic control.

    Note on naming: ``tau`` is DQN's soft update coefficient (kept for compatibility); the M-DQN
    entropy temperature (tau in the paper) is ``temperature``.

    :param policy: The policy model to use (MlpPolicy, CnnPolicy, ...)
    :param env: The environment to learn from (if registered in Gym, can be str)
    :param learning_rate: The learning rate, it can be a function
        of the current progress remaining (from 1 to 0)
    :param buffer_size: size of the replay buffer
    :param learning_starts: how many steps of the model to collect transitions for before learning starts
    :param batch_size: Minibatch size for each gradient update
    :param tau: the soft update coefficient ("Polyak update", between 0 and 1) default 1 for hard update.
        Not the M-DQN temperature, see ``temperature``.
    :param gamma: the discount factor
    :param train_freq: Update the model every ``train_freq`` steps. Alternatively pass a tuple of frequency and unit
        like ``(5, "step")`` or ``(2, "episode")``.
    :param gradient_steps: How many gradient steps to do after each rollout (see ``train_freq``)
        Set to ``-1`` means to do as many gradient steps as steps done in the environment
        during the rollout.
    :param replay_buffer_class: Replay buffer class to use (for instance ``HerReplayBuffer``).
        If ``None``, it will be automatically selected.
    :param replay_buffer_kwargs: Keyword arguments to pass to the replay buffer on creation.
    :param optimize_memory_usage: Enable a memory efficient variant of the replay buffer
        at a cost of more complexity.
        See https://github.com/DLR-RM/stable-baselines3/issues/37#issuecomment-637501195
    :param n_steps: When n_step > 1, uses n-step return (with the NStepReplayBuffer) when updating the Q-value network.
        The M-DQN paper is 1-step: with ``n_steps > 1`` the Munchausen bonus is only added for the first
        action of the n-step segment (a warning is emitted).
    :param target_update_interval: update the target network every ``target_update_interval``
        environment steps.
    :param exploration_fraction: fraction of entire training period over which the exploration rate is reduced
    :param exploration_initial_eps: initial value of random action probability
    :param exploration_final_eps: final value of random action probability
    :param max_grad_norm: The maximum value for the gradient clipping
    :param temperature: entropy temperature tau of the softmax policy ``pi̅ = softmax(q̄ / tau)``
        (> 0; in reward units)
    :param alpha: Munchausen scaling term of the log-policy bonus (>= 0; ``0`` gives Soft-DQN)
    :param l0: lower clipping value of the bonus ``tau * log pi̅(a_t|s_t)`` (<= 0)
    :param stats_window_size: Window size for the rollout logging, specifying the number of episodes to average
        the reported success rate, mean episode length, and mean reward over
    :param tensorboard_log: the log location for tensorboard (if None, no logging)
    :param policy_kwargs: additional arguments to be passed to the policy on creation. See :ref:`mdqn_policies`
    :param verbose: Verbosity level: 0 for no output, 1 for info messages (such as device or wrappers used), 2 for
        debug messages
    :param seed: Seed for the pseudo random generators
    :param device: Device (cpu, cuda, ...) on which the code should be run.
        Setting it to auto, the code will be run on the GPU if possible.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance
    """

    _rules = MDQN_ARGUMENTS
    _save_keys = ("temperature", "alpha", "l0")

    @validated(MDQN_ARGUMENTS)
    def __init__(
        self,
        policy: str | type[DQNPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-4,
        buffer_size: int = 1_000_000,  # 1e6
        learning_starts: int = 100,
        batch_size: int = 32,
        tau: float = 1.0,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 4,
        gradient_steps: int = 1,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        target_update_interval: int = 10000,
        exploration_fraction: float = 0.1,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.05,
        max_grad_norm: float = 10,
        temperature: float = 0.03,
        alpha: float = 0.9,
        l0: float = -1.0,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        if n_steps > 1:
            warnings.warn(
                f"MDQN with n_steps={n_steps}: the Munchausen bonus is only added for the first action of each "
                "n-step segment; the M-DQN paper uses 1-step targets (n_steps=1).",
                stacklevel=3,  # the caller of MDQN(), above validated()'s wrapper
            )
        # Resolve the env here (as BaseAlgorithm would) so an unsupported action space fails with a clear message
        if env is not None:
            env = maybe_make_env(env, verbose)
            check_discrete_action_space("MDQN", env.action_space)

        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            target_update_interval=target_update_interval,
            exploration_fraction=exploration_fraction,
            exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps,
            max_grad_norm=max_grad_norm,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )

        self.temperature = float(temperature)
        self.alpha = float(alpha)
        self.l0 = float(l0)

        if _init_setup_model:
            self._setup_model()

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        # Switch to train mode (this affects batch norm / dropout)
        self.policy.set_training_mode(True)
        # Update learning rate according to schedule
        self._update_learning_rate(self.policy.optimizer)

        losses, bonuses, entropies = [], [], []
        for _ in range(gradient_steps):
            # Sample replay buffer
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            # For n-step replay, discount factor is gamma**n_steps (when no early termination)
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma

            with th.no_grad():
                # Target-network Q-values at s_{t+1} (soft bootstrap) and at s_t (Munchausen bonus)
                q_next_target = self.q_net_target(replay_data.next_observations)
                q_curr_target = self.q_net_target(replay_data.observations)
                # M-DQN target, Eq. 2 of Vieillard et al. (2020)
                target_q_values = munchausen_target(
                    q_next_target,
                    q_curr_target,
                    replay_data.actions,
                    replay_data.rewards,
                    replay_data.dones,
                    discounts,
                    tau=self.temperature,
                    alpha=self.alpha,
                    l0=self.l0,
                )
                bonus = munchausen_bonus(q_curr_target, replay_data.actions, self.temperature, self.alpha, self.l0)
                bonuses.append(bonus.mean().item())
                entropies.append(policy_entropy(q_curr_target, self.temperature).mean().item())

            # Get current Q-values estimates
            current_q_values = self.q_net(replay_data.observations)

            # Retrieve the q-values for the actions from the replay buffer
            current_q_values = th.gather(current_q_values, dim=1, index=replay_data.actions.long())

            # Compute Huber loss (less sensitive to outliers), as in DQN and the M-DQN paper
            loss = F.smooth_l1_loss(current_q_values, target_q_values)
            losses.append(loss.item())

            # Optimize the policy
            self.policy.optimizer.zero_grad()
            loss.backward()
            # Clip gradient norm
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()

        # Increase update counter
        self._n_updates += gradient_steps

        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
        # Mean of alpha * clip(tau * log pi̅(a_t|s_t), l0, 0), the term added to the reward
        self.logger.record("train/munchausen_bonus", np.mean(bonuses))
        # Mean entropy (nats) of the target softmax policy pi̅(.|s_t) on the sampled batch
        self.logger.record("train/policy_entropy", np.mean(entropies))

    def learn(
        self: SelfMDQN,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MDQN",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMDQN:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )
