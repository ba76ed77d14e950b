"""How a saved StaQ CartPole-v1 policy fails: episode lengths and end causes, and how greedy its logits are.

    python benchmark/results/cartpole-plateau/diagnose.py MODEL.zip [MODEL.zip ...] [--episodes 20]

For each model: the deterministic policy (``argmax xi``, as the evaluations) and the behaviour policy
(``pi = softmax(xi)`` mixed with epsilon-uniform, as the training rollouts) are run for ``--episodes``
episodes of CartPole-v1 (seeds 1000, 1001, ...). An episode ends with the pole falling (|theta| > 12 deg),
the cart leaving the track (|x| > 2.4) or the 500-step limit. On the visited states it prints the
median logit gap ``|xi(s, 0) - xi(s, 1)|``, the mean probability of the less likely action under
``pi``, and the median action gap ``|Q(s, 0) - Q(s, 1)|`` of the current critic against its mean ``|Q|``
(the relative precision the critic needs for the argmax to be right), and the largest ``Q`` seen against
the largest soft value any policy can have, ``(c r_max + tau log |A|) / (1 - gamma)`` (a critic above it
has diverged).
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch as th

from staq_sb3 import StaQ


def run(model: StaQ, deterministic: bool, episodes: int) -> str:
    env = gym.make("CartPole-v1")
    ends = {"pole": 0, "cart": 0, "limit": 0}
    lengths, xi_gaps, q_gaps, q_abs, q_max = [], [], [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=1000 + episode)
        for t in range(1, 10_000):
            obs_t = th.as_tensor(obs[None], dtype=th.float32)
            with th.no_grad():
                xi = model.policy.logits(obs_t)[0].numpy()
                q = model.q_net(obs_t)[0].numpy()
            xi_gaps.append(abs(xi[0] - xi[1]))
            q_gaps.append(abs(q[0] - q[1]))
            q_abs.append(float(np.abs(q).mean()))
            q_max.append(float(q.max()))
            action = int(xi.argmax()) if deterministic else int(model.predict(obs, deterministic=False)[0])
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                ends["limit" if truncated else ("cart" if abs(obs[0]) > 2.4 else "pole")] += 1
                lengths.append(t)
                break
    gaps = np.asarray(xi_gaps)
    bound = (model.reward_scale * 1.0 + model.ent_weight * np.log(2)) / (1 - model.gamma)  # CartPole: r = 1
    p_minor = float(np.mean(1.0 / (1.0 + np.exp(gaps))))
    return (
        f"length {np.mean(lengths):5.0f} ± {np.std(lengths):4.0f} | ends: pole {ends['pole']}, cart {ends['cart']}, "
        f"500-step limit {ends['limit']} | median |xi gap| {np.median(gaps):.2f}, P(less likely action) "
        f"{p_minor:.3f} | critic median |Q gap| {np.median(q_gaps):.1f} vs mean |Q| {np.mean(q_abs):.0f}, "
        f"max Q {np.max(q_max):.0f} (largest soft value possible: {bound:.0f})"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("models", nargs="+")
    parser.add_argument("--episodes", type=int, default=20)
    args = parser.parse_args()
    th.set_num_threads(1)
    for path in args.models:
        model = StaQ.load(path, device="cpu")
        weights = model.actor.weights
        print(
            f"{path}: {model._n_policy_updates} policy updates, stack {len(model.actor)}, tau {model.ent_weight:.3f}, "
            f"sum of weights {float(weights.sum()):.3f} (1/tau = {1 / model.ent_weight:.3f})"
        )
        print(f"  deterministic (evaluation): {run(model, True, args.episodes)}")
        print(f"  behaviour (training)      : {run(model, False, args.episodes)}")


if __name__ == "__main__":
    main()
