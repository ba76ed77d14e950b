"""Write the model files that `tests/test_compat.py` loads: StaQ models saved by the code at commit cfe1b96
(stack layouts 2 and 3), with the logits they act on for fixed observations.

Run from a checkout of that commit (the files are committed; this script is the record of how they were made):

    git worktree add --detach /tmp/cfe1b96 cfe1b96
    PYTHONPATH=/tmp/cfe1b96 python tests/data/make_saved_models.py tests/data
"""

import sys
from pathlib import Path

import numpy as np
import torch as th
from gymnasium import spaces

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/ (templates.py)
from templates import VECTOR, BatchNormExtractor, TinyEnv

from staq_sb3 import StaQ

FAST = dict(learning_starts=20, batch_size=8, buffer_size=200, policy_update_interval=20, target_update_interval=5)
MINATAR_GRID = spaces.Box(0, 1, (10, 10, 4), bool)  # MinAtar's observation space
MODELS = {
    # name: (policy, observation space, memory size, policy_kwargs); layout 2 (MLP stacks) for the first three
    "mlp": ("MlpPolicy", VECTOR, 3, {"net_arch": [16, 16]}),
    "mlp_leaky": ("MlpPolicy", VECTOR, 3, {"net_arch": [16], "activation_fn": th.nn.LeakyReLU}),
    "dict_vector": ("MultiInputPolicy", spaces.Dict({"a": VECTOR, "b": VECTOR}), 2, {"net_arch": [8]}),
    # layout 3 (whole networks): a conv body (MinAtarCNN) and an extractor with BatchNorm and Dropout
    "minatar": ("CnnPolicy", MINATAR_GRID, 2, {"features_extractor_kwargs": {"features_dim": 8}}),
    "batchnorm": ("MlpPolicy", VECTOR, 2, {"net_arch": [8], "features_extractor_class": BatchNormExtractor}),
}


def main(out: Path) -> None:
    for name, (policy, space, memory_size, policy_kwargs) in MODELS.items():
        model = StaQ(policy, TinyEnv(space), seed=0, memory_size=memory_size, policy_kwargs=policy_kwargs, **FAST)
        model.learn(110)  # 4 policy updates: every stack full, evictions done
        model.save(out / f"{name}-cfe1b96.zip")
        obs_space = model.observation_space
        obs_space.seed(1)
        samples = [obs_space.sample() for _ in range(8)]
        if isinstance(obs_space, spaces.Dict):
            batch = {k: np.stack([s[k] for s in samples]) for k in obs_space.spaces}
        else:
            batch = np.stack(samples)
        with th.no_grad():
            logits = model.policy.logits(model.policy.obs_to_tensor(batch)[0])
        obs = {k: th.as_tensor(v) for k, v in batch.items()} if isinstance(batch, dict) else th.as_tensor(batch)
        th.save({"obs": obs, "logits": logits, "n_policy_updates": model._n_policy_updates}, out / f"{name}-cfe1b96.pt")
        print(name, model._n_policy_updates, len(model.actor), type(model.actor).__name__)


if __name__ == "__main__":
    main(Path(sys.argv[1]))
