"""Features extractors that SB3 lacks: the MinAtar network body."""

from __future__ import annotations

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

MINATAR_GRID = (10, 10)
"""Height and width of MinAtar's observations (Young & Tian, 2019): ``(10, 10, C)``, channels last."""


def is_minatar_grid(observation_space: spaces.Space) -> bool:
    """Whether ``observation_space`` is a MinAtar grid: a ``Box`` of shape ``(10, 10, C)`` in {0, 1}, boolean
    (what MinAtar's Gymnasium envs give) or uint8. Anything else is left to SB3's image checks."""
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 3:
        return False
    if observation_space.shape[:2] != MINATAR_GRID or observation_space.dtype not in (np.bool_, np.uint8):
        return False
    return bool(np.all(observation_space.low == 0) and np.all(observation_space.high == 1))


class MinAtarCNN(BaseFeaturesExtractor):
    """The network body of the MinAtar paper (Young & Tian, 2019, Section 4): one 3x3 convolution with 16
    channels (stride 1, no padding), ReLU, then a fully connected layer of ``features_dim`` units, ReLU.

    With the head SB3's ``QNetwork`` adds (``net_arch=[]``: one linear layer to the actions) it is the
    paper's DQN network. MinAtar observations are ``(10, 10, C)`` grids in {0, 1}, channels last, and
    not images in SB3's sense (not ``uint8``), so SB3 does not transpose them: this extractor does.

    :param observation_space: a 3-D ``Box``, e.g. MinAtar's ``(10, 10, C)``.
    :param features_dim: units of the fully connected layer (128 in the paper).
    :param n_channels: output channels of the convolution (16 in the paper).
    :param channels_last: the observation is ``(H, W, C)`` (MinAtar's layout); False: ``(C, H, W)``.
    """

    def __init__(
        self, observation_space: spaces.Box, features_dim: int = 128, n_channels: int = 16, channels_last: bool = True
    ) -> None:
        if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 3:
            raise ValueError(
                f"observation_space={observation_space} is invalid: MinAtarCNN expects a 3-D Box, e.g. (10, 10, C)"
            )
        super().__init__(observation_space, features_dim)
        shape = observation_space.shape
        height, width, channels = shape if channels_last else (shape[1], shape[2], shape[0])
        if height < 3 or width < 3:
            raise ValueError(f"observation_space={observation_space} is invalid: a 3x3 convolution needs H, W >= 3")
        self.channels_last = channels_last
        self.cnn = nn.Sequential(nn.Conv2d(channels, n_channels, kernel_size=3, stride=1), nn.ReLU(), nn.Flatten())
        self.linear = nn.Sequential(nn.Linear(n_channels * (height - 2) * (width - 2), features_dim), nn.ReLU())

    def forward(self, observations: th.Tensor) -> th.Tensor:
        """``(batch, H, W, C)`` (or ``(batch, C, H, W)``) -> ``(batch, features_dim)``."""
        x = observations.permute(0, 3, 1, 2) if self.channels_last else observations
        return self.linear(self.cnn(x))
