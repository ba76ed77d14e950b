"""StaQ for Stable-Baselines3: finite-memory entropy-regularised policy mirror descent."""

from staq_sb3.policies import MlpPolicy, StaQPolicy
from staq_sb3.stacked import StackedQNet
from staq_sb3.staq import StaQ

__version__ = "0.1.0"

__all__ = ["MlpPolicy", "StaQ", "StaQPolicy", "StackedQNet", "__version__"]
