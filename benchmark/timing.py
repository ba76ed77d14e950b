"""Training and inference throughput of StaQ vs M and of the baselines (paper App. E, Tables 3-4).

    python -m benchmark.timing [--envs CartPole-v1 DiscreteHopper-v4] [--memory-sizes 1 50 100 300 500]
                               [--algos dqn mdqn ppo trpo] [--train-steps 2000] [--predict-steps 2000]
                               [--threads 1] [--device auto] [--out FILE.md]

Everything is measured side by side in one run on the current machine (the device is printed):

- training throughput: environment steps per second of ``learn()`` continuing a warm model, StaQ with
  a *full* stack of M networks (filled as M policy updates would) at the paper's other settings;
- inference throughput: deterministic ``predict`` + ``env.step`` steps per second, batch 1.

Each algorithm uses our paper configuration ``hyperparams/<algo>.yml`` for that env (network, batch,
replay, ...); budgets are not changed except ``learning_starts``, lowered so the timed window trains.
Ratios are to StaQ M=1 and to DQN. Paper (V100, Hopper): StaQ 10.3 h / 5M steps whatever M (~135
steps/s), DQN 4.9 h (~280 steps/s); inference StaQ 640, DQN 1460 steps/s.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path
from typing import Any

import torch as th
import yaml
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import get_device
from torch import nn

import staq_sb3  # noqa: F401  (registers the discretised MuJoCo ids)
from benchmark.throughput import fill_stack, learn_rate, machine_description, predict_rate

HYPERPARAMS = Path(__file__).resolve().parent.parent / "hyperparams"
ZOO_ONLY_KEYS = {"n_timesteps", "policy", "env_wrapper", "n_envs", "normalize", "frame_stack", "callback"}


def algorithm_class(algo: str) -> type[BaseAlgorithm]:
    from sb3_contrib import TRPO
    from stable_baselines3 import DQN, PPO

    from staq_sb3 import MDQN, StaQ

    return {"staq": StaQ, "mdqn": MDQN, "dqn": DQN, "ppo": PPO, "trpo": TRPO}[algo]


def paper_config(algo: str, env_id: str) -> dict[str, Any]:
    """Constructor kwargs of ``algo`` on ``env_id`` from ``hyperparams/<algo>.yml`` (zoo-only keys dropped)."""
    with open(HYPERPARAMS / f"{algo}.yml") as f:
        entry = dict(yaml.safe_load(f)[env_id])
    kwargs = {k: v for k, v in entry.items() if k not in ZOO_ONLY_KEYS}
    if isinstance(kwargs.get("policy_kwargs"), str):
        kwargs["policy_kwargs"] = eval(kwargs["policy_kwargs"], {"nn": nn, "dict": dict})  # as RL-Zoo does
    for key in ("learning_rate", "clip_range"):
        if isinstance(kwargs.get(key), str) and kwargs[key].startswith("lin_"):
            kwargs[key] = float(kwargs[key][4:])  # constant for timing purposes
    return kwargs


def build(label: str, env_id: str, device: th.device) -> BaseAlgorithm:
    algo, _, m = label.partition("-M")
    kwargs = paper_config(algo, env_id)
    if "learning_starts" in kwargs:
        kwargs["learning_starts"] = 500
    if m:
        kwargs["memory_size"] = int(m)
        kwargs["buffer_size"] = min(kwargs.get("buffer_size", 50_000), 50_000)
    if algo in ("dqn", "mdqn"):
        kwargs["buffer_size"] = min(kwargs.get("buffer_size", 50_000), 100_000)  # 1M would only cost RAM here
    model = algorithm_class(algo)("MlpPolicy", make_vec_env(env_id, n_envs=1, seed=0), device=device, seed=0, **kwargs)
    model.set_logger(Logger(None, []))
    if m:
        fill_stack(model.actor, model.q_net)  # a full stack, as after M policy updates
    return model


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", nargs="+", default=["CartPole-v1", "DiscreteHopper-v4"])
    parser.add_argument("--memory-sizes", nargs="+", type=int, default=[1, 50, 100, 300, 500])
    parser.add_argument("--algos", nargs="+", default=["dqn", "mdqn", "ppo", "trpo"], help="baselines")
    parser.add_argument("--train-steps", type=int, default=2048, help="timed learn() steps per round")
    parser.add_argument("--predict-steps", type=int, default=2000, help="timed predict steps per round")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved repeats (median)")
    parser.add_argument("--warmup-steps", type=int, default=2048 + 600, help="untimed learn() steps first")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--out", default=None, help="also write the markdown table here")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    device = get_device(args.device)  # SB3's: "auto" is CUDA when available
    header = f"Timing on {machine_description(device, args.threads)}"
    print(header, flush=True)
    labels = [f"staq-M{m}" for m in args.memory_sizes] + list(args.algos)
    lines = [header, ""]
    for env_id in args.envs:
        models = {}
        for label in labels:
            model = build(label, env_id, device)
            model.learn(args.warmup_steps)  # warm: past learning_starts / one on-policy rollout
            models[label] = model
        train: dict[str, list[float]] = {label: [] for label in labels}
        infer: dict[str, list[float]] = {label: [] for label in labels}
        for _ in range(args.rounds):
            for label, model in models.items():
                train[label].append(learn_rate(model, args.train_steps))
                infer[label].append(predict_rate(model, env_id, args.predict_steps))
        tr = {k: statistics.median(v) for k, v in train.items()}
        inf = {k: statistics.median(v) for k, v in infer.items()}
        base = f"staq-M{args.memory_sizes[0]}"
        lines += [
            f"### {env_id}",
            "",
            f"| algorithm | train steps/s | / {base} | / DQN | predict steps/s | / {base} | / DQN |",
            "|---|---|---|---|---|---|---|",
        ]
        for label in labels:
            dqn_tr, dqn_inf = tr.get("dqn", float("nan")), inf.get("dqn", float("nan"))
            lines.append(
                f"| {label} | {tr[label]:.0f} | {tr[label] / tr[base]:.2f} | {tr[label] / dqn_tr:.2f} "
                f"| {inf[label]:.0f} | {inf[label] / inf[base]:.2f} | {inf[label] / dqn_inf:.2f} |"
            )
        lines.append("")
        print("\n".join(lines[-len(labels) - 5 :]), flush=True)
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
