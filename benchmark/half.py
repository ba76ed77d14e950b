"""What a half-precision stack costs in policy: KL(pi_float32 || pi_half) and greedy agreement on replay states.

For each environment, StaQ is trained with a float32 stack until the stack is full (``memory_size`` pushes: a
policy update every ``--interval`` steps), then its stack is copied into float16 and bfloat16 stacks (each
stored network rounded once, as a push into a half stack rounds it) and all three are evaluated on the replay
buffer's next states. Per state: ``KL(pi_32 || pi_h) = sum_a pi_32(a) (log pi_32(a) - log pi_h(a))`` and
whether ``argmax xi`` agrees. The critic, targets and cache of a half-stack model stay float32; its cache is
exact with respect to *its own* (rounded) stack, which ``tests/test_stacked.py`` checks.

    python -m benchmark.half --out benchmark/results/half-precision                 # the three envs
    python -m benchmark.half --envs CartPole-v1 --interval 50 --out /tmp/half       # one, quicker
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch as th
import torch.nn.functional as F
from stable_baselines3.common.env_util import make_vec_env

from staq_sb3 import StaQ
from staq_sb3.policies import PreprocessedQNet
from staq_sb3.stacked import QStack

ENVS: dict[str, dict[str, Any]] = {
    # env id: (policy, StaQ arguments beyond the defaults); the paper's per-family entries where they differ
    "CartPole-v1": {"policy": "MlpPolicy"},
    "DiscreteHopper-v4": {"policy": "MlpPolicy", "reward_scale": 1.0, "kl_weight": 10.0, "target_agg": "min"},
    "MinAtar/Breakout-v1": {"policy": "CnnPolicy", "reward_scale": 200.0},
}


@dataclass
class Row:
    env: str
    dtype: str
    states: int
    kl_mean: float
    kl_max: float
    kl_p99: float
    greedy_agreement: float
    logit_error_max: float
    stack_mb: float


def train(env_id: str, memory_size: int, interval: int, seed: int) -> StaQ:
    """StaQ with a float32 stack, trained until ``memory_size`` networks are stored."""
    config = dict(ENVS[env_id])
    policy = config.pop("policy")
    learning_starts = 1000
    steps = learning_starts + memory_size * interval + 1
    model = StaQ(
        policy,
        make_vec_env(env_id, n_envs=1, seed=seed),
        memory_size=memory_size,
        policy_update_interval=interval,
        learning_starts=learning_starts,
        ent_decay_steps=steps // 2,
        seed=seed,
        **config,
    )
    model.learn(steps)
    assert model.actor.full, (len(model.actor), memory_size)
    return model


@th.no_grad()
def compare(model: StaQ, env_id: str, dtype: str, max_states: int, chunk: int) -> Row:
    buffer = model.replay_buffer
    obs = buffer.stored_next_observations()
    obs = obs.reshape(-1, *obs.shape[2:])[:max_states]
    half = QStack(PreprocessedQNet(model.q_net), model.actor.n_actions, model.actor.capacity, dtype=dtype)
    half.load_state_dict(model.actor.state_dict())  # every stored network rounded once
    kl, agree, error = [], [], []
    for start in range(0, len(obs), chunk):
        x = model.policy.preprocess(model.policy.obs_to_tensor(obs[start : start + chunk])[0])
        xi32, xih = model.actor(x), half(x)
        log_p32, log_ph = F.log_softmax(xi32.double(), dim=1), F.log_softmax(xih.double(), dim=1)  # KL ~ 1e-9
        kl.append((log_p32.exp() * (log_p32 - log_ph)).sum(dim=1))
        agree.append(xi32.argmax(dim=1) == xih.argmax(dim=1))
        error.append((xi32 - xih).abs().amax(dim=1))
    kls, agrees = th.cat(kl).double(), th.cat(agree)
    stack_bytes = sum(t.numel() * t.element_size() for t in half.buffers())
    return Row(
        env=env_id,
        dtype=dtype,
        states=len(kls),
        kl_mean=float(kls.mean()),
        kl_max=float(kls.max()),
        kl_p99=float(kls.quantile(0.99)),
        greedy_agreement=float(agrees.double().mean()),
        logit_error_max=float(th.cat(error).max()),
        stack_mb=stack_bytes / 1e6,
    )


def commit() -> str:
    out = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent
    )
    dirty = subprocess.run(["git", "status", "--porcelain", "staq_sb3", "benchmark"], capture_output=True, text=True)
    return out.stdout.strip() + (" (dirty)" if dirty.stdout.strip() else "")


def table(rows: list[Row]) -> str:
    lines = [
        "| env | stack | states | KL mean | KL p99 | KL max | greedy agreement | max abs logit error | stack MB |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.env} | {r.dtype} | {r.states} | {r.kl_mean:.2e} | {r.kl_p99:.2e} | {r.kl_max:.2e} | "
            f"{100 * r.greedy_agreement:.3f}% | {r.logit_error_max:.2e} | {r.stack_mb:.1f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS), choices=list(ENVS))
    parser.add_argument("--memory-size", type=int, default=300)
    parser.add_argument("--interval", type=int, default=100, help="policy update interval (steps) while filling")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-states", type=int, default=50_000)
    parser.add_argument("--chunk", type=int, default=256, help="states per forward pass (activations of M nets)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[Row] = []
    for env_id in args.envs:
        start = time.perf_counter()
        model = train(env_id, args.memory_size, args.interval, args.seed)
        trained = time.perf_counter() - start
        for dtype in ("float16", "bfloat16"):
            rows.append(compare(model, env_id, dtype, args.max_states, args.chunk))
            print(table(rows[-1:]).splitlines()[-1], f"(trained in {trained:.0f} s)", flush=True)
        result = {
            "commit": commit(),
            "machine": f"{platform.processor() or platform.machine()}, torch {th.__version__}",
            "command": "python -m benchmark.half " + " ".join(sys.argv[1:] if argv is None else argv),
            "memory_size": args.memory_size,
            "interval": args.interval,
            "seed": args.seed,
            "rows": [asdict(r) for r in rows],
        }
        (args.out / "half.json").write_text(json.dumps(result, indent=1))
        (args.out / "half.md").write_text(
            f"Made at commit {result['commit']}: M={args.memory_size} stacks filled with a policy update every "
            f"{args.interval} steps, seed {args.seed}, the replay buffer's next states.\n\n{table(rows)}\n"
        )
    print(table(rows))


if __name__ == "__main__":
    main()
