"""StaQ's policies: a stacked Q-network actor and a Q-network critic with twin hard-updated targets.

As SB3's DQN: ``MlpPolicy``, ``CnnPolicy`` and ``MultiInputPolicy`` are one class that builds every
network with :meth:`StaQPolicy.make_q_net` (SB3's ``QNetwork``: a features extractor and an MLP head),
the subclasses only change the default features extractor.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import is_image_space, preprocess_obs
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    NatureCNN,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.dqn.policies import QNetwork
from torch import nn

from staq_sb3.stacked import QStack, StackedModule, StackInput, is_plain_mlp, make_stack
from staq_sb3.torch_layers import MinAtarCNN


class PreprocessedQNet(nn.Module):
    """A ``QNetwork``'s features extractor and head, applied to observations SB3 has already preprocessed.

    The template of a whole-network stack: its parameter and buffer names are the ``QNetwork``'s own
    (``features_extractor.*``, ``q_net.*``), so the critic is pushed as it is.
    """

    def __init__(self, q_net: QNetwork) -> None:
        super().__init__()
        self.features_extractor = q_net.features_extractor
        self.q_net = q_net.q_net

    def forward(self, obs: StackInput) -> th.Tensor:
        return self.q_net(self.features_extractor(obs))


class StaQPolicy(BasePolicy):
    """Policy of StaQ (SPEC Sections 3-5).

    - ``q_net``: the online critic, SB3's DQN ``QNetwork`` (features extractor + MLP head) built by
      :meth:`make_q_net`, last layer zero-initialised so the first critic outputs exactly 0.
    - ``actor``: a stack (:mod:`staq_sb3.stacked`) of up to ``memory_size`` frozen critics;
      ``pi(a|s) = softmax(xi(s))_a`` with ``xi = actor(features(s))``.
    - ``q_net_targets``: the two target networks, hard-updated: a stack of capacity 2 whose ring holds
      the two most recent snapshots of ``q_net`` (a push is "the older takes the newer's weights, the
      newer takes the online ones"), evaluated together in one batched pass.

    The stacks' layout follows the critic: with a parameter-free features extractor (``FlattenExtractor``,
    or ``CombinedExtractor`` of vector spaces) and a plain MLP head, they store only the MLPs, on the
    extracted features (the native acting kernel's layout); otherwise (``NatureCNN``, ``MinAtarCNN``,
    any extractor with parameters or buffers) they store whole networks and take the preprocessed
    observations. Either way ``features(obs)`` is what the stacks take.

    :param observation_space: observation space.
    :param action_space: action space (Discrete).
    :param lr_schedule: learning rate schedule of the critic's optimizer.
    :param memory_size: ``M``, the stack's capacity (set by :class:`~staq_sb3.staq.StaQ`).
    :param net_arch: hidden layers of the critic's head (and of every stacked network); default
        ``[256, 256]`` (the paper's), ``[]`` after ``NatureCNN`` or ``MinAtarCNN`` (as SB3's DQN after
        ``NatureCNN``: the extractor ends with the hidden layer).
    :param activation_fn: activation function of the head.
    :param features_extractor_class: features extractor (default ``FlattenExtractor``).
    :param features_extractor_kwargs: its keyword arguments.
    :param normalize_images: divide image observations by 255 (SB3 semantics).
    :param optimizer_class: critic optimizer (default Adam).
    :param optimizer_kwargs: its keyword arguments.
    """

    action_space: spaces.Discrete
    q_net: QNetwork
    actor: QStack
    q_net_targets: QStack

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
        if not isinstance(action_space, spaces.Discrete):
            raise ValueError(f"action_space={action_space} is invalid: StaQPolicy needs a Discrete action space")
        if isinstance(observation_space, spaces.Dict) and features_extractor_class is FlattenExtractor:
            raise ValueError(
                f"observation_space={observation_space} is invalid for MlpPolicy (FlattenExtractor): "
                "use MultiInputPolicy (SB3's CombinedExtractor) for a Dict observation space"
            )
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
        )
        if net_arch is None:
            net_arch = [] if issubclass(features_extractor_class, (NatureCNN, MinAtarCNN)) else [256, 256]
        self.net_arch = list(net_arch)
        self.activation_fn = activation_fn
        self.memory_size = memory_size
        self.n_actions = int(action_space.n)
        self.net_args = {
            "observation_space": self.observation_space,
            "action_space": self.action_space,
            "net_arch": self.net_arch,
            "activation_fn": self.activation_fn,
            "normalize_images": normalize_images,
        }
        self._build(lr_schedule)

    def make_q_net(self) -> QNetwork:
        """A critic with its own features extractor, as SB3's ``DQNPolicy.make_q_net``."""
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        return QNetwork(**net_args).to(self.device)

    @property
    def stores_mlps(self) -> bool:
        """True: the stacks hold the critic's MLP head only, on features of a parameter-free extractor."""
        extractor = self.q_net.features_extractor
        has_state = any(True for _ in extractor.parameters()) or any(True for _ in extractor.buffers())
        return not has_state and is_plain_mlp(self.q_net.q_net) is not None

    def make_stack(self, capacity: int) -> QStack:
        """An empty stack of ``capacity`` copies of the critic, in the layout :attr:`stores_mlps` says."""
        if self.stores_mlps:
            return make_stack(self.q_net.q_net, self.n_actions, capacity).to(self.device)
        return StackedModule(PreprocessedQNet(self.q_net), self.n_actions, capacity).to(self.device)

    def _build(self, lr_schedule: Schedule) -> None:
        self.q_net = self.make_q_net()
        self._check_features_extractor()
        # Iteration 0's critic outputs exactly 0, so the first policy is uniform (SPEC Sec. 5)
        last = self.q_net.q_net[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.q_net_targets = self.make_stack(2)
        for _ in range(2):
            self.q_net_targets.push(self.q_net)
        self.actor = self.make_stack(self.memory_size)
        self.optimizer = self.optimizer_class(self.q_net.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    @th.no_grad()
    def _check_features_extractor(self) -> None:
        """The extractor must map ``n`` observations to ``(n, features_dim)`` at every call (two probes)."""
        extractor = self.q_net.features_extractor
        was_training = extractor.training
        extractor.train(False)
        space = copy.deepcopy(self.observation_space)  # sampled here: the env's space keeps its random state
        space.seed(0)
        try:
            for n in (1, 3):
                samples = [space.sample() for _ in range(n)]
                if isinstance(space, spaces.Dict):
                    batch: Any = {key: np.stack([s[key] for s in samples]) for key in space.spaces}
                else:
                    batch = np.stack(samples)
                obs, _ = self.obs_to_tensor(batch)
                shape = tuple(self.q_net.extract_features(obs, extractor).shape)
                if shape != (n, self.q_net.features_dim):
                    raise ValueError(
                        f"features_extractor_class={type(extractor).__name__} is invalid: it returned shape {shape} "
                        f"for {n} observation(s), expected ({n}, features_dim={self.q_net.features_dim}) at every call"
                    )
        finally:
            extractor.train(was_training)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:  # type: ignore[no-untyped-def]
        # The stacks' checks run before any child (the critic first) is loaded: a refused file changes nothing
        self.actor.check_state_dict(state_dict, prefix + "actor.")
        self.q_net_targets.check_state_dict(state_dict, prefix + "q_net_targets.")
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def features(self, obs: PyTorchObs) -> StackInput:
        """What the stacks take: the extracted features ``(batch, features_dim)`` when they store MLPs, else
        the preprocessed observations (SB3's ``preprocess_obs``: images / 255, one-hot, a dict for Dict spaces)."""
        if isinstance(self.actor, StackedModule):
            return preprocess_obs(obs, self.observation_space, normalize_images=self.normalize_images)
        features = self.q_net.extract_features(obs, self.q_net.features_extractor)
        if features.shape[1:] != (self.q_net.features_dim,):
            raise ValueError(
                f"features_extractor_class={type(self.q_net.features_extractor).__name__} is invalid: it returned "
                f"shape {tuple(features.shape)}, expected (batch, features_dim={self.q_net.features_dim})"
            )
        return features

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
        """Train or eval mode of the online critic (BatchNorm, Dropout); stored networks are always in eval mode."""
        self.q_net.set_training_mode(mode)
        self.training = mode


MlpPolicy = StaQPolicy


def default_cnn_extractor(
    observation_space: spaces.Space, normalize_images: bool = True
) -> type[BaseFeaturesExtractor]:
    """``NatureCNN`` for images (SB3's ``CnnPolicy``), ``MinAtarCNN`` for other 3-D grids such as MinAtar's
    ``(10, 10, C)`` in {0, 1}, which are not images in SB3's sense and too small for ``NatureCNN``."""
    if is_image_space(observation_space, check_channels=False, normalized_image=not normalize_images):
        return NatureCNN
    if isinstance(observation_space, spaces.Box) and len(observation_space.shape) == 3:
        return MinAtarCNN
    return NatureCNN  # which refuses the space with SB3's message


class CnnPolicy(StaQPolicy):
    """StaQ policy for image observations: ``NatureCNN`` as SB3's DQN ``CnnPolicy`` (``MinAtarCNN`` for
    MinAtar-like grids, see :func:`default_cnn_extractor`); every other argument as :class:`StaQPolicy`."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        memory_size: int = 300,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        if features_extractor_class is None:
            features_extractor_class = default_cnn_extractor(observation_space, normalize_images)
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            memory_size,
            net_arch,
            activation_fn,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images,
            optimizer_class,
            optimizer_kwargs,
        )


class MultiInputPolicy(StaQPolicy):
    """StaQ policy for Dict observations: SB3's ``CombinedExtractor``, as SB3's DQN ``MultiInputPolicy``."""

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        memory_size: int = 300,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = CombinedExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            memory_size,
            net_arch,
            activation_fn,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images,
            optimizer_class,
            optimizer_kwargs,
        )
