"""StaQ's policies: a stacked Q-network actor and a Q-network critic with twin hard-updated targets.

As SB3's DQN: ``MlpPolicy``, ``CnnPolicy`` and ``MultiInputPolicy`` are one class that builds its critic
with :meth:`StaQPolicy.make_q_net` (SB3's ``QNetwork``: a features extractor and an MLP head); the
subclasses only change the default features extractor. The stacks (actor and targets) are built from the
critic itself and hold copies of the whole of it, extractor included (:mod:`staq_sb3.stacked`).
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import (
    BaseFeaturesExtractor,
    CombinedExtractor,
    FlattenExtractor,
    NatureCNN,
)
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.dqn.policies import QNetwork
from torch import nn

from staq_sb3.stacked import STACK_DTYPES, QStack, StackInput, StateDictError, TwinTargets
from staq_sb3.torch_layers import MinAtarCNN, is_minatar_grid


class PreprocessedQNet(nn.Module):
    """A ``QNetwork``'s features extractor and head, applied to observations SB3 has already preprocessed:
    the template of the stacks. Its parameter and buffer names are the ``QNetwork``'s own
    (``features_extractor.*``, ``q_net.*``), so the critic is pushed as it is."""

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
    - ``actor``: a :class:`~staq_sb3.stacked.QStack` of up to ``memory_size`` frozen copies of the critic;
      ``pi(a|s) = softmax(xi(s))_a`` with ``xi = actor(preprocess(obs))``.
    - ``twin_targets``: the critic's two target networks (:class:`~staq_sb3.stacked.TwinTargets`), hard-updated.

    Both stacks take preprocessed observations (:meth:`preprocess`: SB3's ``preprocess_obs``) and run every
    stored network in eval mode, whatever the policy's mode.

    :param observation_space: observation space.
    :param action_space: action space (Discrete).
    :param lr_schedule: learning rate schedule of the critic's optimizer.
    :param memory_size: ``M``, the actor's capacity (set by :class:`~staq_sb3.staq.StaQ`).
    :param stack_dtype: ``"float32"``, ``"float16"`` or ``"bfloat16"``: what the actor's stored networks are kept
        in (set by :class:`~staq_sb3.staq.StaQ`); the critic and its targets are float32.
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
    twin_targets: TwinTargets

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        memory_size: int = 300,
        stack_dtype: str = "float32",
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
        if stack_dtype not in STACK_DTYPES:
            raise ValueError(f"stack_dtype={stack_dtype!r} is invalid: expected one of {tuple(STACK_DTYPES)}")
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
        self.stack_dtype = stack_dtype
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

    def _build(self, lr_schedule: Schedule) -> None:
        self.q_net = self.make_q_net()
        sample = self._check_features_extractor()
        # Iteration 0's critic outputs exactly 0, so the first policy is uniform (SPEC Sec. 5)
        last = self.q_net.q_net[-1]
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        template = PreprocessedQNet(self.q_net)
        self.twin_targets = TwinTargets(template, self.n_actions).to(self.device)
        self.actor = QStack(template, self.n_actions, self.memory_size, self.stack_dtype).to(self.device)
        for stack in (self.twin_targets, self.actor):
            stack.probe(self.q_net, self.preprocess(sample))  # vmap may not batch a custom extractor
        for _ in range(2):
            self.twin_targets.update(self.q_net)
        self.optimizer = self.optimizer_class(self.q_net.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    @th.no_grad()
    def _check_features_extractor(self) -> PyTorchObs:
        """The extractor must map ``n`` observations to ``(n, features_dim)`` at every call (two probes); returns
        the last probe's batch (for :meth:`~staq_sb3.stacked.QStack.probe`)."""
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
        return obs

    # -- state dicts: a refused file changes nothing -----------------------------------------------------
    def converted_state_dict(self, state_dict: Mapping[str, th.Tensor]) -> dict[str, th.Tensor]:
        """``state_dict`` in the current layout: the stacks' old layouts converted (layouts 2 and 3), the
        targets' old name ``q_net_targets.*`` (before 0.2.0) renamed ``twin_targets.*``."""
        old = "q_net_targets."
        out = {("twin_targets." + k[len(old) :] if k.startswith(old) else k): v for k, v in state_dict.items()}
        out = self.actor.converted_state_dict(out, "actor.")
        return self.twin_targets.converted_state_dict(out, "twin_targets.")

    def check_state_dict(self, state_dict: Mapping[str, th.Tensor], strict: bool = True) -> dict[str, th.Tensor]:
        """Everything ``load_state_dict`` checks, before anything is written; returns the dict in the current layout.

        :raises StateDictError: a stack's layout, memory size, ``count`` / ``pos`` or shapes do not fit, a tensor has
            another shape than this policy's, or (``strict``) keys are missing or unexpected.
        """
        old = "q_net_targets."
        renamed = {("twin_targets." + k[len(old) :] if k.startswith(old) else k): v for k, v in state_dict.items()}
        self.actor.check_state_dict(renamed, "actor.")
        self.twin_targets.check_state_dict(renamed, "twin_targets.")
        converted = self.converted_state_dict(state_dict)
        own = self.state_dict()
        if strict and converted.keys() != own.keys():
            missing, extra = sorted(own.keys() - converted.keys()), sorted(converted.keys() - own.keys())
            raise StateDictError(
                f"the policy's parameters do not fit this model: missing {missing[:8]}, unexpected {extra[:8]}"
                " (a model of another architecture, net_arch or policy)"
            )
        shapes = [
            f"{k} {tuple(v.shape)} (this model's: {tuple(own[k].shape)})"
            for k, v in converted.items()
            if k in own and tuple(v.shape) != tuple(own[k].shape)
        ]
        if shapes:
            raise StateDictError(
                f"the policy's parameters do not fit this model: {'; '.join(shapes[:8])} (another net_arch or policy)"
            )
        return converted

    def load_state_dict(self, state_dict: Mapping[str, Any], strict: bool = True, assign: bool = False) -> Any:
        """torch's ``load_state_dict``, all or nothing: the whole dict is checked first (with ``strict``, its keys
        too: a missing or unexpected key raises :class:`~staq_sb3.stacked.StateDictError`, a ``RuntimeError`` as
        torch's own), then loaded. ``strict=False`` loads what is given (a critic alone, say) and leaves the rest."""
        self.check_state_dict(state_dict, strict=strict)
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    def _load_from_state_dict(  # type: ignore[no-untyped-def]
        self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
    ) -> None:
        # Everything is checked before any child (the critic first) is loaded, and old layouts are converted
        # in the dict the children are loaded from: a refused file changes nothing
        local = {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)}
        # torch passes strict=True here whatever the caller asked; the keys were checked by load_state_dict
        converted = self.check_state_dict(local, strict=False)
        for key in [k for k in state_dict if k.startswith(prefix)]:
            del state_dict[key]
        state_dict.update({prefix + k: v for k, v in converted.items()})
        super()._load_from_state_dict(
            state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs
        )

    # -- the policy --------------------------------------------------------------------------------------
    def preprocess(self, obs: PyTorchObs) -> StackInput:
        """What the stacks take: SB3's ``preprocess_obs`` (images / 255, one-hot, a dict for Dict spaces)."""
        return preprocess_obs(obs, self.observation_space, normalize_images=self.normalize_images)

    def logits(self, obs: PyTorchObs) -> th.Tensor:
        """``xi(s)``, shape ``(batch, n_actions)``."""
        return self.actor(self.preprocess(obs))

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
                stack_dtype=self.stack_dtype,
                lr_schedule=self._dummy_schedule,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                features_extractor_class=self.features_extractor_class,
                features_extractor_kwargs=self.features_extractor_kwargs,
            )
        )
        return data


MlpPolicy = StaQPolicy


def default_cnn_extractor(
    observation_space: spaces.Space, normalize_images: bool = True
) -> type[BaseFeaturesExtractor]:
    """``MinAtarCNN`` for MinAtar's grids (:func:`~staq_sb3.torch_layers.is_minatar_grid`: ``(10, 10, C)`` in
    {0, 1}, boolean or uint8, too small for ``NatureCNN``); ``NatureCNN`` (SB3's ``CnnPolicy``) for everything
    else, whose own checks refuse a space that is not an image, with SB3's message (a normalised float image
    needs ``normalize_images=False``)."""
    return MinAtarCNN if is_minatar_grid(observation_space) else NatureCNN


class CnnPolicy(StaQPolicy):
    """StaQ policy for image observations: ``NatureCNN`` as SB3's DQN ``CnnPolicy`` (``MinAtarCNN`` for
    MinAtar's grids, see :func:`default_cnn_extractor`); every other argument as :class:`StaQPolicy`."""

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        lr_schedule: Schedule,
        memory_size: int = 300,
        stack_dtype: str = "float32",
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
            stack_dtype,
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
        stack_dtype: str = "float32",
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
            stack_dtype,
            net_arch,
            activation_fn,
            features_extractor_class,
            features_extractor_kwargs,
            normalize_images,
            optimizer_class,
            optimizer_kwargs,
        )
