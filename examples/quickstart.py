"""Train StaQ on CartPole-v1 for a few minutes on a CPU and compare it with the uniform policy.

    python examples/quickstart.py [--steps 30000]

Short-run settings (a policy update every 1000 steps, M = 50, entropy decayed over 20K steps) so
that a laptop sees learning in minutes; the paper's settings are StaQ's defaults.
"""

from __future__ import annotations

import argparse
import time

import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from staq_sb3 import StaQ


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20_000, help="environment steps of training")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    th.set_num_threads(1)

    eval_env = make_vec_env("CartPole-v1", n_envs=1, seed=args.seed + 100)
    model = StaQ(
        "MlpPolicy",
        make_vec_env("CartPole-v1", n_envs=1, seed=args.seed),
        policy_update_interval=1000,
        memory_size=50,
        ent_decay_steps=20_000,
        learning_starts=500,
        seed=args.seed,
    )
    before, _ = evaluate_policy(model, eval_env, n_eval_episodes=20, deterministic=False)
    start = time.perf_counter()
    model.learn(args.steps, progress_bar=True)
    elapsed = time.perf_counter() - start
    after, after_std = evaluate_policy(model, eval_env, n_eval_episodes=20, deterministic=True)
    print(f"StaQ on CartPole-v1, {args.steps} steps in {elapsed:.0f} s ({args.steps / elapsed:.0f} steps/s)")
    print(f"  policy updates: {model._n_policy_updates}, stack size: {len(model.actor)}/{model.memory_size}")
    print(f"  return before training (uniform policy): {before:.1f}")
    print(f"  return after training (deterministic):   {after:.1f} +/- {after_std:.1f}  (max 500)")
    model.save("staq_cartpole")
    print("  saved to staq_cartpole.zip; reload with StaQ.load('staq_cartpole')")


if __name__ == "__main__":
    main()
