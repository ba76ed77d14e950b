"""StaQ's policy: a stacked Q-network actor and a Q-network critic with twin hard-updated targets."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.dqn.policies import QNetwork
from torch import nn

from staq_sb3.stacked import StackedQNet, linear_layers


class StaQPolicy(BasePolicy):
    """Policy of StaQ (SPEC Sec. 3-5).

    - ``actor``: a :class:`~staq_sb3.stacked.StackedQNet` of up to ``memory_size`` frozen critics;
      ``pi(a|s) = softmax(xi(s))_a`` with ``xi = actor(features(s))``.
    - ``q_net``: the online critic (SB3's DQN ``QNetwork``), last layer zero-initialised so the
      first critic outputs exactly 0.
    - ``q_net_targets``: the two target networks, hard-updated: a ``StackedQNet`` of capacity 2 whose
      ring holds the two most recent snapshots of ``q_net`` (a push is "the older takes the newer's
      weights, the newer takes the online ones"), evaluated together in one batched pass.

    Observations go through SB3's preprocessing and a parameter-free features extractor
    (``FlattenExtractor``: any Box observation, e.g. MinAtar's 10x10xC, is flattened); the stack sees
    the same flattened features as the critic's MLP.

    :param observation_space: observation space.
    :param action_space: action space (Discrete).
    :param lr_schedule: learning rate schedule of the critic's optimizer.
    :param memory_size: ``M``, the stack's capacity (set by :class:`~staq_sb3.staq.StaQ`).
    :param net_arch: hidden layers of the critic (and of every stacked network); default ``[256, 256]``.
    :param activation_fn: activation function.
    :param features_extractor_class: a features extractor *without parameters* (default ``FlattenExtractor``).
    :param features_extractor_kwargs: its keyword arguments.
    :param normalize_images: divide image observations by 255 (SB3 semantics).
    :param optimizer_class: critic optimizer (default Adam).
    :param optimizer_kwargs: its keyword arguments.
    """

    action_space: spaces.Discrete

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        memory_size: int = 300,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
        )
        if not isinstance(action_space, spaces.Discrete):
            raise ValueError(f"StaQPolicy needs a Discrete action space, got {action_space}")
        self.net_arch = [256, 256] if net_arch is None else list(net_arch)
        self.activation_fn = activation_fn
        self.memory_size = memory_size
        self.n_actions = int(action_space.n)
        self._build(lr_schedule)

    def _make_q_net(self) -> QNetwork:
        features_extractor = self.make_features_extractor()
        if any(True for _ in features_extractor.parameters()):
            raise ValueError(
                f"features_extractor_class={type(features_extractor).__name__} has parameters: the stacked actor "
                "stores MLPs on flattened observations only (SPEC Sec. 3); use FlattenExtractor"
            )
        return QNetwork(
            self.observation_space,
            self.action_space,
            features_extractor=features_extractor,
            features_dim=features_extractor.features_dim,
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            normalize_images=self.normalize_images,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        self.q_net = self._make_q_net()
        # Iteration 0's critic outputs exactly 0, so the first policy is uniform (SPEC Sec. 5)
        last = linear_layers(self.q_net)[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.q_net_targets = StackedQNet(
            n_inputs=self.q_net.features_dim,
            n_actions=self.n_actions,
            net_arch=self.net_arch,
            capacity=2,
            activation_fn=self.activation_fn,
        )
        for _ in range(2):
            self.q_net_targets.push(self.q_net)
        self.actor = StackedQNet(
            n_inputs=self.q_net.features_dim,
            n_actions=self.n_actions,
            net_arch=self.net_arch,
            capacity=self.memory_size,
            activation_fn=self.activation_fn,
        )
        self.optimizer = self.optimizer_class(self.q_net.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def features(self, obs: PyTorchObs) -> th.Tensor:
        """Preprocessed, flattened observations ``(batch, features_dim)``, as the critic's MLP sees them."""
        return self.q_net.extract_features(obs, self.q_net.features_extractor)

    def logits(self, obs: PyTorchObs) -> th.Tensor:
        """``xi(s)``, shape ``(batch, n_actions)``."""
        return self.actor(self.features(obs))

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """``argmax xi`` if deterministic, else a sample of ``pi = softmax(xi)`` (no epsilon)."""
        xi = self.logits(observation)
        if deterministic:
            return xi.argmax(dim=1)
        return th.multinomial(th.softmax(xi, dim=1), 1)[:, 0]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                memory_size=self.memory_size,
                lr_schedule=self._dummy_schedule,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                features_extractor_class=self.features_extractor_class,
                features_extractor_kwargs=self.features_extractor_kwargs,
            )
        )
        return data

    def set_training_mode(self, mode: bool) -> None:
        self.q_net.set_training_mode(mode)
        self.training = mode


MlpPolicy = StaQPolicy
