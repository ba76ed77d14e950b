"""StaQ for Stable-Baselines3: finite-memory entropy-regularised policy mirror descent."""

from staq_sb3.envs import register_envs
from staq_sb3.mdqn import MDQN
from staq_sb3.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, StaQPolicy
from staq_sb3.stacked import QStack, TwinTargets
from staq_sb3.staq import StaQ
from staq_sb3.torch_layers import MinAtarCNN

__version__ = "0.2.1a0"

# The paper's environment ids (discretised MuJoCo, MinAtar with the 5000-step cap); cheap and idempotent
register_envs()

__all__ = [
    "MDQN",
    "CnnPolicy",
    "MinAtarCNN",
    "MlpPolicy",
    "MultiInputPolicy",
    "QStack",
    "StaQ",
    "StaQPolicy",
    "TwinTargets",
    "__version__",
    "register_envs",
]
