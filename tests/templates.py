"""Small environments and networks over which the stack and policy tests run (the ``template`` fixture).

Each template is a policy a user could pick: ``mlp`` (MlpPolicy, the MLP stack layout), ``cnn``
(CnnPolicy with NatureCNN on a tiny uint8 image), ``dict`` (MultiInputPolicy on a Dict of an image and a
vector) and ``batchnorm`` (MlpPolicy with an extractor holding BatchNorm and Dropout); ``minatar``
(CnnPolicy on MinAtar's 10x10x4 boolean grid, MinAtarCNN) runs where a test names it. :class:`MLPNet` and
:func:`mlp_stack` are a bare MLP critic and its stack, for tests of the stack alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, create_mlp
from torch import nn

from staq_sb3.policies import StaQPolicy
from staq_sb3.stacked import QStack
from staq_sb3.staq import StaQ

N_ACTIONS = 3


class TinyEnv(gym.Env):
    """Random observations of ``observation_space``; reward 1 for action 0; episodes of 20 steps."""

    def __init__(self, observation_space: spaces.Space, n_actions: int = N_ACTIONS) -> None:
        self.observation_space = observation_space
        self.action_space = spaces.Discrete(n_actions)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self.observation_space.seed(int(self.np_random.integers(2**31)))
        self._t = 0
        return self.observation_space.sample(), {}

    def step(self, action: int) -> tuple[Any, float, bool, bool, dict]:
        self._t += 1
        return self.observation_space.sample(), float(action == 0), False, self._t >= 20, {}


IMAGE = spaces.Box(0, 255, (36, 36, 1), np.uint8)  # the smallest image NatureCNN takes, channels last
VECTOR = spaces.Box(-1.0, 1.0, (5,), np.float32)
GRID = spaces.Box(0, 1, (10, 10, 4), bool)  # MinAtar's: 10x10, 4 channels, channels last, boolean


class BatchNormExtractor(BaseFeaturesExtractor):
    """Linear -> BatchNorm -> ReLU -> Dropout: train and eval mode differ (as SB3's own tests use)."""

    def __init__(self, observation_space: spaces.Box, features_dim: int = 16) -> None:
        super().__init__(observation_space, features_dim)
        n_in = int(np.prod(observation_space.shape))
        self.net = nn.Sequential(
            nn.Flatten(), nn.Linear(n_in, features_dim), nn.BatchNorm1d(features_dim), nn.ReLU(), nn.Dropout(0.5)
        )

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return self.net(observations)


@dataclass
class Template:
    name: str
    observation_space: spaces.Space
    policy: str
    policy_kwargs: dict[str, Any] = field(default_factory=dict)

    def env(self) -> TinyEnv:
        return TinyEnv(self.observation_space)

    def make_policy(self, memory_size: int = 3, seed: int = 0) -> StaQPolicy:
        th.manual_seed(seed)
        policy_class = StaQ.policy_aliases[self.policy]
        kwargs = {"net_arch": [16], **self.policy_kwargs}
        space = self.observation_space
        if self.policy == "CnnPolicy" and space is IMAGE:
            space = spaces.Box(0, 255, (1, 36, 36), np.uint8)  # what SB3's VecTransposeImage gives the policy
        if self.policy == "MultiInputPolicy":
            space = spaces.Dict({"image": spaces.Box(0, 255, (1, 36, 36), np.uint8), "vector": VECTOR})
        return policy_class(space, spaces.Discrete(N_ACTIONS), lambda _: 1e-3, memory_size=memory_size, **kwargs)

    def sample_obs(self, policy: StaQPolicy, n: int, seed: int = 0) -> Any:
        """``n`` observations of the policy's space, as a torch batch."""
        space = policy.observation_space
        space.seed(seed)
        samples = [space.sample() for _ in range(n)]
        if isinstance(space, spaces.Dict):
            batch: Any = {key: np.stack([s[key] for s in samples]) for key in space.spaces}
        else:
            batch = np.stack(samples)
        return policy.obs_to_tensor(batch)[0]


TEMPLATES = {
    "mlp": Template("mlp", VECTOR, "MlpPolicy"),
    "cnn": Template("cnn", IMAGE, "CnnPolicy", {"features_extractor_kwargs": {"features_dim": 16}}),
    "dict": Template(
        "dict",
        spaces.Dict({"image": IMAGE, "vector": VECTOR}),
        "MultiInputPolicy",
        {"features_extractor_kwargs": {"cnn_output_dim": 8}},
    ),
    "batchnorm": Template("batchnorm", VECTOR, "MlpPolicy", {"features_extractor_class": BatchNormExtractor}),
    "minatar": Template("minatar", GRID, "CnnPolicy", {"features_extractor_kwargs": {"features_dim": 16}}),
}


@th.no_grad()
def randomize(policy: StaQPolicy, seed: int) -> None:
    """Give the critic new random weights and, where it has BatchNorm, new running statistics."""
    th.manual_seed(seed)
    for p in policy.q_net.parameters():
        p.normal_(0.0, 0.3)
    for name, b in policy.q_net.named_buffers():
        if b.is_floating_point():
            b.uniform_(0.5, 1.5) if name.endswith("running_var") else b.normal_(0.0, 0.3)


class MLPNet(nn.Module):
    """A critic as the stacks see it: a parameter-free extractor (flatten) and an MLP head (SB3's ``create_mlp``)."""

    def __init__(self, n_in: int, n_actions: int, arch: list[int], activation: type[nn.Module] = nn.ReLU) -> None:
        super().__init__()
        self.features_extractor = nn.Flatten()
        self.q_net = nn.Sequential(*create_mlp(n_in, n_actions, arch, activation))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.q_net(self.features_extractor(x))


def mlp_net(seed: int, n_in: int, arch: list[int], n_actions: int, activation: type[nn.Module] = nn.ReLU) -> MLPNet:
    th.manual_seed(seed)
    return MLPNet(n_in, n_actions, arch, activation)


def mlp_stack(
    n_in: int, n_actions: int, arch: list[int], capacity: int, activation: type[nn.Module] = nn.ReLU, **kwargs: Any
) -> QStack:
    """An empty stack of MLP critics (the MLP evaluator)."""
    return QStack(MLPNet(n_in, n_actions, arch, activation), n_actions, capacity, **kwargs)
