"""Performance targets of StaQ (issue 5), each printed as a ratio of two things timed in one run.

    python -m benchmark.throughput [--threads 1] [--device auto|cpu|cuda] [--quick] [--out FILE]

Hopper-sized networks (obs 11, 7 actions, 256x256 ReLU) and M = 300 unless stated:

1. acting forward (batch 1 and 8, full stack) / memory-bandwidth floor, where the floor is the
   stack's weight bytes read by ``tensor.sum()`` on a buffer of the same size, timed in this run;
1b. ``kernel``: the native kernel alone on stacked ``(M, in, out)`` tensors of float32, float16 and
   bfloat16 weights (issue 25), CartPole-sized (4-256-256-2) and Hopper-sized nets, batch 1 and 8:
   each acting time / the time to read that stack's bytes (weights and biases) once, side by side;
2. policy update + logits-cache refresh of a full 50K buffer: M = 300 / M = 1;
3. steady-state ``learn()`` throughput (full stack, full 50K replay buffer), paper settings, one gradient
   step of batch 256 per environment step: StaQ (M = 300 and M = 1) / SB3 DQN with the same network,
   n_envs = 1 and 8; and StaQ M = 300 without its worker thread (``overlap_acting`` and
   ``overlap_targets`` off: one core, as DQN) / DQN;
3b. ``--only threads``: ``learn()`` under torch's default threads, ``torch.set_num_threads(1)`` and
   ``OMP_NUM_THREADS=1`` (fresh processes): StaQ M = 300 / DQN and StaQ's worker thread on / off;
3c. ``--only overlap``: what a second thread can gain on this machine: acting on a worker thread beside a
   gradient step, each timed alone and together (cores that slow each other cap the worker's gain);
3d. the NaN/inf check of each environment step's data (``staq_sb3.guards``) / a ``learn()`` step (goal 2%);
4. resident memory of StaQ M = 300 and DQN (fresh subprocesses), stack bytes / raw weight bytes;
5. on CUDA only: deterministic acting steps/s on DiscreteHopper-v4 (paper DQN: 1460, StaQ: 640),
   training M = 300 / M = 1, and device-to-host synchronisations per training step;
6. ``--only conv`` (not in the default run): whole-network stacks (issue 11) of M = 300 MinAtar-sized CNNs
   (MinAtarCNN on 10x10x4) and NatureCNNs (4x84x84, ~2 GB): stack bytes / raw bytes, acting forward
   (batch 1 and 8) / the time to read the stack's bytes, and ``learn()`` steps/s of StaQ CnnPolicy
   M = 300 / SB3 DQN with the same MinAtarCNN network on MinAtar/Breakout (NatureCNN ``learn()`` is
   not timed: on a CPU a step of 300 NatureCNNs takes seconds); ``--only conv-learn``: those ``learn()``
   rows alone.

Timings are medians of repeats interleaved between the compared programs, so that a noisy machine
slows both; the ``learn()`` rates run the programs in order and then in reverse in every round, so that a
machine that drifts favours none of them. Nothing here is a unit test: read the ratios, not the seconds.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import get_device

import staq_sb3  # noqa: F401  (registers DiscreteHopper-v4)
from staq_sb3 import MinAtarCNN, StaQ, kernels
from staq_sb3.policies import CnnPolicy, StaQPolicy
from staq_sb3.stacked import QStack

ENV_ID = "DiscreteHopper-v4"
NET_ARCH = [256, 256]
OBS_DIM, N_ACTIONS = 11, 7


@dataclass
class Result:
    """One target: ``measured`` compared with ``goal`` in direction ``sense`` ("<=" or ">=")."""

    name: str
    measured: float
    goal: float | None
    sense: str
    detail: str

    @property
    def met(self) -> bool | None:
        if self.goal is None:
            return None
        return self.measured <= self.goal if self.sense == "<=" else self.measured >= self.goal


def median_time(fn: Callable[[], Any], repeats: int, sync: Callable[[], None] = lambda: None) -> float:
    """Median wall time of ``fn`` (seconds) over ``repeats`` calls after two warm-up calls."""
    fn()
    fn()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def interleaved(fns: dict[str, Callable[[], float]], rounds: int) -> dict[str, float]:
    """``rounds`` rounds of rates (work per second), each running every measurement in the given order and then
    in the reverse order, its rate per name that of the two runs' total time (a machine that drifts steadily,
    faster or slower, would otherwise favour the first of every round); the median over rounds per name."""
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(rounds):
        forward = {name: fn() for name, fn in fns.items()}
        backward = {name: fns[name]() for name in reversed(fns)}
        for name in fns:
            samples[name].append(2.0 / (1.0 / forward[name] + 1.0 / backward[name]))
    return {name: statistics.median(values) for name, values in samples.items()}


def device_sync(device: th.device) -> Callable[[], None]:
    return th.cuda.synchronize if device.type == "cuda" else (lambda: None)


def bandwidth_floor(n_bytes: int, device: th.device) -> Callable[[], Any]:
    """A call that reads ``n_bytes`` once (``sum()`` of a float32 buffer of that size): the memory-bandwidth
    floor of anything that must read that many bytes."""
    buffer = th.randn(n_bytes // 4, device=device)
    return buffer.sum


def fill_stack(stack: QStack, q_net: th.nn.Module) -> None:
    """Push ``q_net`` until ``stack`` is full, each with weight ``1 / M``: the stack as after ``M`` policy
    updates (acting and updates read every slot whatever their values)."""
    while not stack.full:
        stack.push(q_net, 1.0 / stack.capacity)


def full_stack(memory_size: int, device: th.device) -> QStack:
    """A full stack of ``memory_size`` Hopper-sized critics (StaQ's ``MlpPolicy``: SB3's ``create_mlp`` head)."""
    space, n_actions = spaces.Box(-1, 1, (OBS_DIM,)), spaces.Discrete(N_ACTIONS)
    policy = StaQPolicy(space, n_actions, lambda _: 1e-4, memory_size=memory_size, net_arch=NET_ARCH).to(device)
    fill_stack(policy.actor, policy.q_net)
    return policy.actor


# -- 1. acting forward vs the bandwidth floor ------------------------------------------------
def acting_vs_bandwidth(device: th.device, repeats: int) -> list[Result]:
    stack = full_stack(300, device)
    n_bytes = sum(t.numel() * t.element_size() for name, t in stack.named_buffers() if name.endswith("__weight"))
    read = bandwidth_floor(n_bytes, device)
    sync = device_sync(device)
    results = []
    with th.no_grad():
        for batch in (1, 8):
            x = th.randn(batch, OBS_DIM, device=device)

            def forward_torch() -> float:
                with kernels.native(False):
                    return median_time(lambda: stack(x), repeats, sync)

            times = interleaved(
                {
                    "forward": lambda: median_time(lambda: stack(x), repeats, sync),
                    "forward_torch": forward_torch,
                    "read": lambda: median_time(read, repeats, sync),
                },
                rounds=10,  # cheap (about 1 s a round), and the ratio of memory-bound timings is noisy
            )
            ratio = times["forward"] / times["read"]
            kernel = kernels.load() if device.type == "cpu" else None
            path = f"native {kernel.isa} kernel" if kernel is not None else "torch"
            results.append(
                Result(
                    f"acting forward, batch {batch}, M=300 / bandwidth floor",
                    ratio,
                    1.5,
                    "<=",
                    f"forward ({path}) {times['forward'] * 1e3:.2f} ms, torch.baddbmm path "
                    f"{times['forward_torch'] * 1e3:.2f} ms; reading {n_bytes / 1e6:.0f} MB {times['read'] * 1e3:.2f} ms "
                    f"({n_bytes / times['read'] / 1e9:.1f} GB/s)",
                )
            )
    return results


# -- 1b. the kernel on half-precision stacks --------------------------------------------------
KERNEL_NETS = {"CartPole-sized 4-256-256-2": [4, 256, 256, 2], "Hopper-sized 11-256-256-7": [11, 256, 256, 7]}
KERNEL_DTYPES = (th.float32, th.float16, th.bfloat16)


def stacked_layers(sizes: list[int], memory_size: int, dtype: th.dtype) -> list[tuple[th.Tensor, th.Tensor]]:
    """The kernel's operands for ``memory_size`` MLPs of widths ``sizes``: ``(M, in, out)`` weights and
    ``(M, out)`` biases of ``dtype``, random (acting reads every slot whatever their values)."""
    gen = th.Generator().manual_seed(0)
    return [
        (
            (th.randn(memory_size, a, b, generator=gen) / a**0.5).to(dtype),
            th.randn(memory_size, b, generator=gen).to(dtype),
        )
        for a, b in itertools.pairwise(sizes)
    ]


def kernel_acting_dtypes(repeats: int, memory_size: int = 300) -> list[Result]:
    """``kernels.stack_mlp`` (all layers, ReLU) on float32, float16 and bfloat16 stacks, timed in turn with
    the reads of a float32 stack's bytes and a half stack's bytes: acting / the read of its own stack's
    bytes (goal 1.5, as the acting rows), and each half stack's time / the float32 stack's in the detail."""
    kernel = kernels.load()
    if kernel is None:
        print("  (no native kernel here: no kernel rows)", flush=True)
        return []
    cpu = th.device("cpu")
    dtypes = [dtype for dtype in KERNEL_DTYPES if dtype in kernel.dtypes]
    results = []
    for net, sizes in KERNEL_NETS.items():
        stacks = {dtype: stacked_layers(sizes, memory_size, dtype) for dtype in dtypes}
        n_bytes = {
            dtype: sum(t.numel() * t.element_size() for layer in stacks[dtype] for t in layer) for dtype in dtypes
        }
        reads = {size: bandwidth_floor(size, cpu) for size in set(n_bytes.values())}
        for batch in (1, 8):
            x = th.randn(batch, sizes[0])
            fns: dict[str, Callable[[], float]] = {
                str(dtype): (lambda layers=layers: median_time(lambda: kernels.stack_mlp(x, layers), repeats))
                for dtype, layers in stacks.items()
            }
            fns.update({f"read {size}": (lambda read=read: median_time(read, repeats)) for size, read in reads.items()})
            times = interleaved(fns, rounds=10)  # memory-bound timings on a shared machine are noisy
            for dtype in dtypes:
                act, read = times[str(dtype)], times[f"read {n_bytes[dtype]}"]
                name = str(dtype).removeprefix("torch.")
                results.append(
                    Result(
                        f"kernel acting, {net}, batch {batch}, M={memory_size}, {name} / reading its stack",
                        act / read,
                        1.5,
                        "<=",
                        f"{kernel.isa} kernel {act * 1e3:.2f} ms ({act / times[str(th.float32)]:.2f}x float32); "
                        f"reading {n_bytes[dtype] / 1e6:.1f} MB {read * 1e3:.2f} ms ({n_bytes[dtype] / read / 1e9:.1f} GB/s)",
                    )
                )
    return results


# -- 2. policy update + cache refresh -------------------------------------------------------
def staq_model(memory_size: int, device: th.device, n_envs: int = 1, **kwargs: Any) -> StaQ:
    env = make_vec_env(ENV_ID, n_envs=n_envs, seed=0)
    params = dict(
        memory_size=memory_size,
        policy_update_interval=5000,
        learning_starts=1000,
        batch_size=256,
        buffer_size=50_000,
        train_freq=1,
        gradient_steps=-1 if n_envs > 1 else 1,
        policy_kwargs=dict(net_arch=NET_ARCH),
        device=device,
        seed=0,
    )
    params.update(kwargs)
    model = StaQ("MlpPolicy", env, **params)
    model.set_logger(Logger(None, []))
    fill_stack(model.actor, model.q_net)
    return model


def fill_buffer(model: StaQ | DQN, n: int) -> None:
    """Fill a replay buffer with ``n`` random transitions (the refresh cost depends only on the count)."""
    buffer = model.replay_buffer
    rng = np.random.default_rng(0)
    rows = n // buffer.n_envs
    buffer.observations[:rows] = rng.normal(size=buffer.observations[:rows].shape)
    buffer.next_observations[:rows] = rng.normal(size=buffer.next_observations[:rows].shape)
    buffer.actions[:rows] = rng.integers(0, N_ACTIONS, size=buffer.actions[:rows].shape)
    buffer.pos, buffer.full = rows % buffer.buffer_size, rows >= buffer.buffer_size


def policy_update_cost(device: th.device, repeats: int) -> list[Result]:
    models = {m: staq_model(m, device) for m in (1, 300)}
    for model in models.values():
        fill_buffer(model, 50_000)
        model.num_timesteps = 50_000
    sync = device_sync(device)
    times = interleaved(
        {
            f"M={m}": (lambda model=model: median_time(model._policy_update, repeats, sync))
            for m, model in models.items()
        },
        rounds=2,
    )
    ratio = times["M=300"] / times["M=1"]
    return [
        Result(
            "policy update + refresh of 50K logits: M=300 / M=1",
            ratio,
            1.2,
            "<=",
            f"M=300 {times['M=300'] * 1e3:.0f} ms, M=1 {times['M=1'] * 1e3:.0f} ms",
        )
    ]


# -- 3. end-to-end learn() throughput -------------------------------------------------------
def dqn_model(device: th.device, n_envs: int = 1) -> DQN:
    env = make_vec_env(ENV_ID, n_envs=n_envs, seed=0)
    return DQN(
        "MlpPolicy",
        env,
        learning_rate=1e-4,
        buffer_size=50_000,
        learning_starts=1000,
        batch_size=256,
        train_freq=1,
        gradient_steps=-1 if n_envs > 1 else 1,
        target_update_interval=200,
        policy_kwargs=dict(net_arch=NET_ARCH),
        device=device,
        seed=0,
    )


def learn_rate(model: BaseAlgorithm, steps: int) -> float:
    """Environment steps per second of ``model.learn(steps)`` continuing a warm model."""
    sync = device_sync(model.device)
    sync()
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    sync()
    return steps / (time.perf_counter() - start)


def learn_throughput(device: th.device, steps: int, rounds: int) -> list[Result]:
    results = []
    for n_envs in (1, 8):
        models: dict[str, StaQ | DQN] = {
            "StaQ M=300": staq_model(300, device, n_envs),
            "StaQ M=300 float16": staq_model(300, device, n_envs, stack_dtype="float16"),
            "StaQ M=1": staq_model(1, device, n_envs),
            "DQN": dqn_model(device, n_envs),
        }
        if device.type == "cpu":  # what the worker thread (a second core) buys
            models["StaQ M=300, one thread"] = staq_model(
                300, device, n_envs, overlap_acting=False, overlap_targets=False
            )
        for model in models.values():
            # steady state: a full 50K replay buffer (and a full stack), past learning_starts
            fill_buffer(model, 50_000)
            model.learn(1500)
        rates = interleaved({name: (lambda m=m: learn_rate(m, steps)) for name, m in models.items()}, rounds)
        goal = 0.5 if n_envs == 1 else 0.8
        for name in [name for name in models if name.startswith("StaQ")]:
            results.append(
                Result(
                    f"learn() steps/s, n_envs={n_envs}: {name} / DQN",
                    rates[name] / rates["DQN"],
                    goal if name in ("StaQ M=300", "StaQ M=300 float16") else None,
                    ">=",
                    f"{name} {rates[name]:.0f} steps/s, DQN {rates['DQN']:.0f} steps/s",
                )
            )
    return results


# -- 3b. learn() under the thread settings users run -----------------------------------------
THREAD_SETTINGS: dict[str, tuple[dict[str, str], int | None]] = {
    # name: (environment variables of the fresh process, torch.set_num_threads(n) in it or None)
    "torch's default": ({}, None),
    "torch.set_num_threads(1)": ({}, 1),  # what rl_zoo3.train --num-threads 1 does
    "OMP_NUM_THREADS=1": ({"OMP_NUM_THREADS": "1"}, None),
}

_THREADS_SCRIPT = """
import json, sys, warnings, torch as th
warnings.filterwarnings("ignore", message=".*is out of date", category=DeprecationWarning)
if {set_threads!r} is not None:
    th.set_num_threads({set_threads!r})
sys.path.insert(0, {root!r})
from benchmark.throughput import staq_model, dqn_model, fill_buffer, learn_rate, interleaved
cpu = th.device("cpu")
models = {{
    "StaQ M=300": staq_model(300, cpu),
    "StaQ M=300, worker off": staq_model(300, cpu, overlap_acting=False, overlap_targets=False),
    "DQN": dqn_model(cpu),
}}
for model in models.values():
    fill_buffer(model, 50_000)
    model.learn(1500)
rates = interleaved({{name: (lambda m=m: learn_rate(m, {steps})) for name, m in models.items()}}, {rounds})
print(json.dumps(rates))
"""


def thread_settings(root: str, steps: int, rounds: int) -> list[Result]:
    """``learn()`` steps/s, n_envs=1, under each of :data:`THREAD_SETTINGS`, each in a fresh process
    (thread settings do not reset): StaQ M=300 / DQN and StaQ with its worker thread on / off."""
    results = []
    for name, (env_vars, set_threads) in THREAD_SETTINGS.items():
        env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
        script = _THREADS_SCRIPT.format(root=root, set_threads=set_threads, steps=steps, rounds=rounds)
        out = subprocess.run(
            [sys.executable, "-c", script], capture_output=True, text=True, check=True, env=env | env_vars
        )
        rates = json.loads(out.stdout.strip().splitlines()[-1])
        staq, off, dqn = rates["StaQ M=300"], rates["StaQ M=300, worker off"], rates["DQN"]
        results += [
            Result(
                f"learn() steps/s, n_envs=1, {name}: StaQ M=300 / DQN",
                staq / dqn,
                0.7,
                ">=",
                f"StaQ {staq:.0f} steps/s, DQN {dqn:.0f} steps/s",
            ),
            Result(
                f"learn() steps/s, n_envs=1, {name}: StaQ M=300 worker on / off",
                staq / off,
                1.0,
                ">=",
                f"on {staq:.0f} steps/s, off {off:.0f} steps/s",
            ),
        ]
    return results


# -- 3c. what two threads gain on this machine: acting beside a gradient step -----------------
def overlap_capacity(repeats: int, rounds: int = 3, memory_size: int = 300) -> list[Result]:
    """How much StaQ's worker thread can gain here: the acting forward (M=300 stack, batch 1, on a worker thread
    set up as StaQ's) and a gradient step (critic forward/backward + twin targets, batch 256, on this thread),
    each timed alone and then both at once. On two cores that do not slow each other, "together / alone" is
    ~1 for both and the overlap speedup approaches ``(act + grad) / max(act, grad)``; on cores that share
    their execution units or memory bandwidth, both slow down and a worker gains little."""
    import threading

    from staq_sb3.threads import worker_initializer

    cpu = th.device("cpu")
    space, n_actions = spaces.Box(-1, 1, (OBS_DIM,)), spaces.Discrete(N_ACTIONS)
    policy = StaQPolicy(space, n_actions, lambda _: 1e-4, memory_size=memory_size)
    fill_stack(policy.actor, policy.q_net)
    obs, batch = th.randn(1, OBS_DIM, device=cpu), th.randn(256, OBS_DIM, device=cpu)
    actions, targets = th.randint(0, N_ACTIONS, (256, 1)), th.randn(256, 1)
    optimizer = th.optim.Adam(policy.q_net.parameters(), 1e-4)

    def act() -> None:
        with th.no_grad():
            policy.logits(obs)

    def grad() -> None:
        with th.no_grad():
            policy.twin_targets(policy.preprocess(batch))
        loss = ((policy.q_net(batch).gather(1, actions) - targets) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()

    def per_call(fn: Callable[[], None], n: int) -> float:
        start = time.perf_counter()
        for _ in range(n):
            fn()
        return (time.perf_counter() - start) / n

    n_act, n_grad = 10 * repeats, 20 * repeats
    per_call(act, 10), per_call(grad, 10)  # warm-up
    samples: dict[str, list[float]] = {"act": [], "grad": [], "act together": [], "grad together": []}
    for _ in range(rounds):
        samples["act"].append(per_call(act, n_act))
        samples["grad"].append(per_call(grad, n_grad))
        beside: dict[str, float] = {}

        def worker() -> None:
            worker_initializer()
            beside["act"] = per_call(act, n_act)

        thread = threading.Thread(target=worker)
        thread.start()
        samples["grad together"].append(per_call(grad, n_grad))
        thread.join()
        samples["act together"].append(beside["act"])
    t = {name: statistics.median(values) for name, values in samples.items()}
    serial, overlapped = t["act"] + t["grad"], max(t["act together"], t["grad together"])
    return [
        Result(
            f"acting forward M={memory_size} on a worker thread, beside a gradient step / alone",
            t["act together"] / t["act"],
            None,
            "<=",
            f"together {t['act together'] * 1e3:.2f} ms, alone {t['act'] * 1e3:.2f} ms",
        ),
        Result(
            "gradient step (batch 256), beside acting on a worker thread / alone",
            t["grad together"] / t["grad"],
            None,
            "<=",
            f"together {t['grad together'] * 1e3:.2f} ms, alone {t['grad'] * 1e3:.2f} ms",
        ),
        Result(
            "speedup two threads can give an acting + gradient step here: serial / overlapped",
            serial / overlapped,
            None,
            ">=",
            f"serial {serial * 1e3:.2f} ms, overlapped {overlapped * 1e3:.2f} ms "
            f"(on two independent cores: {serial / max(t['act'], t['grad']):.2f})",
        ),
    ]


# -- 3d. the worker thread's auto setting against on and off ------------------------------------------
def overlap_auto(steps: int, rounds: int) -> list[Result]:
    """``learn()`` steps/s with the worker thread on, off, and left to StaQ (``None``: timed and decided as it
    learns, :class:`~staq_sb3.threads.OverlapTuner`), for a tiny critic (32x32, M=50) and a Hopper-sized one
    (256x256, M=300). The auto setting should match the faster of the two: auto / best >= 0.97 (noise)."""
    cpu = th.device("cpu")
    results = []
    for name, memory_size, arch in (("32x32, M=50", 50, [32, 32]), ("256x256, M=300", 300, NET_ARCH)):
        models = {
            setting: staq_model(
                memory_size, cpu, policy_kwargs=dict(net_arch=arch), overlap_acting=flag, overlap_targets=flag
            )
            for setting, flag in (("auto", None), ("on", True), ("off", False))
        }
        for model in models.values():
            fill_buffer(model, 50_000)
            model.learn(2500)  # past learning_starts and the auto setting's timing of a full stack
        rates = interleaved({s: (lambda m=m: learn_rate(m, steps)) for s, m in models.items()}, rounds)
        decided = models["auto"]._tuner.decisions
        choice = "on" if decided and decided[-1][1] else "off"
        best = max(rates["on"], rates["off"])
        results.append(
            Result(
                f"learn() steps/s, {name}: worker auto / the faster of on and off",
                rates["auto"] / best,
                0.97,
                ">=",
                f"auto {rates['auto']:.0f} (chose {choice}), on {rates['on']:.0f}, off {rates['off']:.0f} steps/s",
            )
        )
    return results


# -- 3e. the finite-data check of every environment step ----------------------------------------
def step_check_cost(
    device: th.device,
    steps: int,
    rounds: int,
    all_n_envs: tuple[int, ...] = (1, 8),
    memory_sizes: tuple[int, ...] = (1, 300),
    warm_up: int = 1500,
) -> list[Result]:
    """``DataGuards._check_step`` (NaN/inf in a step's rewards, observations and a final observation) /
    one ``learn()`` step, n_envs = 1 and 8, StaQ M = 1 (the cheapest learn step: the largest ratio) and
    M = 300; the check timed on a step where one env's episode ended (its final observation is checked too)."""
    results = []
    for n_envs in all_n_envs:
        models = {m: staq_model(m, device, n_envs) for m in memory_sizes}
        for model in models.values():
            fill_buffer(model, 50_000)
            model.learn(warm_up)  # past learning_starts (1000): training steps
        model = models[memory_sizes[0]]
        obs = model.env.reset()
        rewards, dones = np.ones(n_envs, np.float32), np.zeros(n_envs, bool)
        dones[0] = True
        infos: list[dict[str, Any]] = [{"terminal_observation": obs[0].copy()}] + [{} for _ in range(n_envs - 1)]
        check = model._check_step
        repeats = 200

        def check_time() -> float:
            def checks() -> None:
                for _ in range(repeats):
                    check(obs, rewards, dones, infos)

            return median_time(checks, 5) / repeats

        fns: dict[str, Callable[[], float]] = {"check": check_time}
        fns.update({f"M={m}": (lambda model=model: 1.0 / learn_rate(model, steps)) for m, model in models.items()})
        times = interleaved(fns, rounds)
        for m in models:
            step = n_envs * times[f"M={m}"]  # one check per vectorised step of n_envs environment steps
            results.append(
                Result(
                    f"finite-data check / learn() step, n_envs={n_envs}, StaQ M={m}",
                    times["check"] / step,
                    0.02,
                    "<=",
                    f"check {times['check'] * 1e6:.1f} us, learn() step {step * 1e3:.2f} ms",
                )
            )
    return results


# -- 4. memory --------------------------------------------------------------------------------
_RSS_SCRIPT = """
import json, sys, torch as th
th.set_num_threads(1)
sys.path.insert(0, {root!r})
from benchmark.throughput import staq_model, dqn_model, fill_buffer
model = staq_model(300, th.device("cpu")) if {algo!r} == "staq" else dqn_model(th.device("cpu"))
fill_buffer(model, 50_000)
with open("/proc/self/status") as f:
    rss = next(int(line.split()[1]) for line in f if line.startswith("VmRSS"))
print(json.dumps({{"rss_mb": rss / 1024}}))
"""


def memory(root: str) -> list[Result]:
    rss = {}
    for algo in ("staq", "dqn"):
        out = subprocess.run(
            [sys.executable, "-c", _RSS_SCRIPT.format(root=root, algo=algo)], capture_output=True, text=True, check=True
        )
        rss[algo] = json.loads(out.stdout.strip().splitlines()[-1])["rss_mb"]
    stack = full_stack(300, th.device("cpu"))
    stored = sum(t.numel() * t.element_size() for t in stack.buffers())
    raw = 300 * 4 * sum(p.numel() for p in th.nn.Linear(OBS_DIM, 256).parameters())
    raw += 300 * 4 * sum(p.numel() for p in th.nn.Linear(256, 256).parameters())
    raw += 300 * 4 * sum(p.numel() for p in th.nn.Linear(256, N_ACTIONS).parameters())
    return [
        Result(
            "stack bytes / raw weight bytes, M=300",
            stored / raw,
            1.1,
            "<=",
            f"{stored / 1e6:.1f} MB for {raw / 1e6:.1f} MB of weights",
        ),
        Result(
            "resident memory: StaQ M=300 / DQN (50K buffer)",
            rss["staq"] / rss["dqn"],
            None,
            "<=",
            f"StaQ {rss['staq']:.0f} MB, DQN {rss['dqn']:.0f} MB",
        ),
    ]


# -- 5. GPU ------------------------------------------------------------------------------------
def predict_rate(model: BaseAlgorithm, env_id: str, steps: int) -> float:
    """Deterministic ``predict`` + ``env.step`` steps per second (batch 1), as in the paper's App. E."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    sync = device_sync(model.device)
    start = time.perf_counter()
    for _ in range(steps):
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            obs, _ = env.reset()
    sync()
    return steps / (time.perf_counter() - start)


def gpu_acting(device: th.device, steps: int) -> list[Result]:
    model = staq_model(300, device)
    predict_rate(model, ENV_ID, steps // 4)  # warm-up
    rate = statistics.median(predict_rate(model, ENV_ID, steps) for _ in range(3))
    return [
        Result(
            "deterministic acting steps/s, M=300, DiscreteHopper-v4",
            rate,
            1460.0,
            ">=",
            "paper: StaQ 640, DQN 1460 (V100)",
        )
    ]


def gpu_training(device: th.device, steps: int) -> list[Result]:
    models = {m: staq_model(m, device) for m in (300, 1)}
    for model in models.values():
        model.learn(1500)
    rates = interleaved({m: (lambda model=model: learn_rate(model, steps)) for m, model in models.items()}, rounds=2)
    # device-to-host synchronisations per training step (CUDA's sync debug mode warns on each)
    model = models[300]
    th.cuda.set_sync_debug_mode("warn")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model.learn(100, reset_num_timesteps=False)
    th.cuda.set_sync_debug_mode(0)
    syncs = sum("synchroniz" in str(w.message) for w in caught) / 100
    return [
        Result(
            "learn() steps/s on GPU: M=300 / M=1",
            rates[300] / rates[1],
            0.95,
            ">=",
            f"M=300 {rates[300]:.0f}, M=1 {rates[1]:.0f} steps/s",
        ),
        Result("device-to-host syncs per training step", syncs, 1.0, "<=", "the action sent to the environment is one"),
    ]


# -- 6. conv stacks (issue 11): whole-network stacks of MinAtar-sized CNNs and NatureCNN ----------
MINATAR_ENV_ID = "MinAtar/Breakout-v1"  # 10x10x4 grid in {0, 1}, 3 actions


def conv_policy(kind: str, memory_size: int, device: th.device, stack_dtype: str = "float32") -> StaQPolicy:
    """A full stack of ``memory_size`` critics: ``"minatar"`` (MinAtarCNN on 10x10x4: conv 16, 128 units)
    or ``"nature"`` (NatureCNN on 4x84x84, Atari's frame stack, 6 actions)."""
    if kind == "minatar":
        space: spaces.Box = spaces.Box(0, 1, (10, 10, 4), bool)
        n_actions = 3
    else:
        space, n_actions = spaces.Box(0, 255, (4, 84, 84), np.uint8), 6
    policy = CnnPolicy(
        space, spaces.Discrete(n_actions), lambda _: 1e-4, memory_size=memory_size, stack_dtype=stack_dtype
    ).to(device)
    fill_stack(policy.actor, policy.q_net)
    return policy


def conv_acting(device: th.device, repeats: int, kinds: tuple[str, ...], memory_size: int = 300) -> list[Result]:
    results = []
    sync = device_sync(device)
    for kind in kinds:
        policy = conv_policy(kind, memory_size, device)
        n_bytes = sum(t.numel() * t.element_size() for t in policy.actor.buffers())
        raw = memory_size * sum(t.numel() * t.element_size() for t in policy.q_net.state_dict().values())
        read = bandwidth_floor(n_bytes, device)
        name = {"minatar": "MinAtar-sized CNN", "nature": "NatureCNN"}[kind]
        results.append(
            Result(
                f"stack bytes / raw bytes of M={memory_size} networks, {name}",
                n_bytes / raw,
                1.1,
                "<=",
                f"{n_bytes / 1e6:.0f} MB for {raw / 1e6:.0f} MB of parameters and buffers",
            )
        )
        half = conv_policy(kind, memory_size, device, "float16").actor
        half_bytes = sum(t.numel() * t.element_size() for t in half.buffers())
        del half
        results.append(
            Result(
                f"stack bytes, M={memory_size}, {name}: float16 / float32",
                half_bytes / n_bytes,
                0.51,
                "<=",
                f"{half_bytes / 1e6:.0f} MB in float16, {n_bytes / 1e6:.0f} MB in float32",
            )
        )
        n = max(3, repeats // 4) if kind == "nature" else repeats  # a NatureCNN stack's forward takes ~1 s on a CPU
        for batch in (1, 8):
            space = policy.observation_space
            obs = th.as_tensor(np.stack([space.sample() for _ in range(batch)]), device=device)
            actor = policy.actor

            def forward(direct: bool) -> float:
                actor.use("conv" if direct else "vmap")  # the conv evaluator (default), or vmap of functional_call
                try:
                    return median_time(lambda: policy.logits(obs), n, sync)
                finally:
                    actor.use("conv")

            with th.no_grad():
                times = interleaved(
                    {
                        "forward": lambda: forward(True),
                        "vmap": lambda: forward(False),
                        "read": lambda: median_time(read, n, sync),
                    },
                    rounds=3 if kind == "nature" else 10,
                )
            results.append(
                Result(
                    f"acting forward, batch {batch}, M={memory_size}, {name} / bandwidth floor",
                    times["forward"] / times["read"],
                    2.0 if kind == "minatar" else None,
                    "<=",
                    f"forward {times['forward'] * 1e3:.1f} ms (vmap of functional_call {times['vmap'] * 1e3:.1f} ms); "
                    f"reading {n_bytes / 1e6:.0f} MB {times['read'] * 1e3:.1f} ms ({n_bytes / times['read'] / 1e9:.1f} GB/s)",
                )
            )
    return results


def fill_image_buffer(model: StaQ | DQN, n: int) -> None:
    """``fill_buffer`` for image/grid observations: random {0, 1} grids, random actions."""
    buffer = model.replay_buffer
    rng = np.random.default_rng(0)
    rows = n // buffer.n_envs
    for array in (buffer.observations, buffer.next_observations):
        array[:rows] = rng.random(array[:rows].shape) < 0.1
    buffer.actions[:rows] = rng.integers(0, int(model.action_space.n), size=buffer.actions[:rows].shape)
    buffer.pos, buffer.full = rows % buffer.buffer_size, rows >= buffer.buffer_size


def conv_learn_throughput(device: th.device, steps: int, rounds: int) -> list[Result]:
    """StaQ CnnPolicy (MinAtarCNN) M=300 / SB3 DQN with the same network, MinAtar/Breakout, paper settings."""
    common = dict(
        learning_rate=1e-4,
        buffer_size=50_000,
        learning_starts=1000,
        batch_size=256,
        train_freq=1,
        gradient_steps=1,
        target_update_interval=200,
        policy_kwargs=dict(features_extractor_class=MinAtarCNN, net_arch=[]),
        device=device,
        seed=0,
    )
    models: dict[str, StaQ | DQN] = {}
    for name, dtype in (("StaQ CNN M=300", "float32"), ("StaQ CNN M=300 float16", "float16")):
        staq = StaQ(
            "CnnPolicy", make_vec_env(MINATAR_ENV_ID, n_envs=1, seed=0), memory_size=300, stack_dtype=dtype, **common
        )  # type: ignore[arg-type]
        staq.set_logger(Logger(None, []))
        fill_stack(staq.actor, staq.q_net)
        models[name] = staq
    models["DQN"] = DQN("CnnPolicy", make_vec_env(MINATAR_ENV_ID, n_envs=1, seed=0), **common)  # type: ignore[arg-type]
    for model in models.values():
        fill_image_buffer(model, 50_000)
        model.learn(1500)
    rates = interleaved({name: (lambda m=m: learn_rate(m, steps)) for name, m in models.items()}, rounds)
    return [
        Result(
            f"learn() steps/s, n_envs=1, MinAtar-sized CNN: {name} / DQN",
            rates[name] / rates["DQN"],
            0.5,
            ">=",
            f"StaQ {rates[name]:.0f} steps/s, DQN {rates['DQN']:.0f} steps/s (MinAtarCNN, batch 256)",
        )
        for name in models
        if name != "DQN"
    ]


def report(results: list[Result], header: str) -> str:
    lines = [header, "", "| target | measured | goal | met | detail |", "|---|---|---|---|---|"]
    for r in results:
        goal = "-" if r.goal is None else f"{r.sense} {r.goal:g}"
        met = {None: "-", True: "yes", False: "**no**"}[r.met]
        lines.append(f"| {r.name} | {r.measured:.3g} | {goal} | {met} | {r.detail} |")
    return "\n".join(lines)


def machine_description(device: th.device, threads: int) -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    gpu = f", GPU {th.cuda.get_device_name(device)}" if device.type == "cuda" else ""
    return (
        f"{cpu}, {th.get_num_threads()} torch thread(s) (asked {threads}){gpu}; torch {th.__version__}, device {device}"
    )


SECTIONS = (
    "acting", "kernel", "update", "learn", "threads", "overlap", "auto", "checks", "memory", "gpu", "conv", "conv-learn"
)  # fmt: skip
"""What ``--only`` can name; every section but ``conv`` and ``conv-learn`` (CNN stacks, NatureCNNs of ~2 GB) runs by
default."""


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (the issue's figures: 1)")
    parser.add_argument("--device", default="auto", help="auto, cpu or cuda")
    parser.add_argument("--quick", action="store_true", help="fewer repeats and steps (a smoke run, noisier)")
    parser.add_argument(
        "--only",
        nargs="*",
        default=None,
        choices=SECTIONS,
        help=f"sections (default: all but conv): {' '.join(SECTIONS)}",
    )
    parser.add_argument("--out", default=None, help="also write the markdown table (and a .json beside it) here")
    args = parser.parse_args(argv)

    th.set_num_threads(args.threads)
    # each make_vec_env of DiscreteHopper-v4 (the paper's env version) repeats gymnasium's v5 notice
    warnings.filterwarnings("ignore", message=".*DiscreteHopper-v4 is out of date", category=DeprecationWarning)
    device = get_device(args.device)  # SB3's: "auto" is CUDA when available
    repeats, steps, rounds = (5, 300, 1) if args.quick else (20, 1500, 3)
    sections = set(args.only or [name for name in SECTIONS if not name.startswith("conv")])
    results: list[Result] = []
    header = f"StaQ throughput targets on {machine_description(device, args.threads)}"
    print(header, flush=True)
    root = str(__import__("pathlib").Path(__file__).resolve().parent.parent)
    steps_run: list[tuple[str, Callable[[], list[Result]]]] = [
        ("acting", lambda: acting_vs_bandwidth(device, repeats)),
        ("kernel", lambda: kernel_acting_dtypes(repeats) if device.type == "cpu" else []),
        ("update", lambda: policy_update_cost(device, max(3, repeats // 4))),
        ("learn", lambda: learn_throughput(device, steps, rounds)),
        ("threads", lambda: thread_settings(root, steps, rounds) if device.type == "cpu" else []),
        ("overlap", lambda: overlap_capacity(repeats) if device.type == "cpu" else []),
        ("auto", lambda: overlap_auto(steps, rounds) if device.type == "cpu" else []),
        ("checks", lambda: step_check_cost(device, steps, rounds)),
        ("memory", lambda: memory(root)),
    ]
    if device.type == "cuda":
        steps_run += [("gpu", lambda: gpu_acting(device, 2000) + gpu_training(device, steps))]
    # conv stacks (NatureCNN M=300 holds ~2 GB): run when named, e.g. --only conv
    steps_run += [
        (
            "conv",
            lambda: conv_acting(device, repeats, ("minatar", "nature")) + conv_learn_throughput(device, steps, rounds),
        ),
        ("conv-learn", lambda: conv_learn_throughput(device, steps, rounds)),
    ]
    for name, fn in steps_run:
        if name not in sections:
            continue
        start = time.perf_counter()
        section = fn()
        results += section
        for r in section:
            print(f"  {r.name}: {r.measured:.3g} (goal {r.sense} {r.goal}) [{r.detail}]", flush=True)
        print(f"  ({name} took {time.perf_counter() - start:.0f} s)", flush=True)
    table = report(results, header)
    print("\n" + table)
    if args.out:
        with open(args.out, "w") as f:
            f.write(table + "\n")
        with open(args.out.rsplit(".", 1)[0] + ".json", "w") as f:
            json.dump({"machine": header, "results": [asdict(r) | {"met": r.met} for r in results]}, f, indent=2)


if __name__ == "__main__":
    main()
