"""Checkpoints from which a stopped ``learn()`` continues as the same run: :class:`ResumableCheckpoint`.

SB3's ``CheckpointCallback`` saves the model; a ``learn()`` restarted from that file is a new run (new random
streams, a reset environment, no evaluation history). A :class:`ResumableCheckpoint` saves everything the
continuation depends on, and restores it when the same training is started again with the same callback:

- the model: networks, optimiser, every saved attribute (``num_timesteps``, update counters, schedules'
  position, the last observation, the episode statistics) and the replay buffer (for StaQ with its logits
  cache, and the acting logits and the critic's log accumulators, which no save file holds);
- the random streams: Python's ``random``, numpy's global generator, torch's (CPU and CUDA), and those of
  every space (the model's and the environments');
- the environments, training and evaluation: every wrapper's state and the simulator's (classic control's
  arrays, MuJoCo's full integration state with ``mj_getState``), including each env's own generator;
- the callbacks' counters and histories (``n_calls``, an ``EvalCallback``'s evaluations, its best return), so
  ``evaluations.npz`` keeps its earlier rows; the logger's pending values and the files of its CSV / JSON /
  text outputs (kept up to the checkpoint, then appended to); ``Monitor`` files likewise.

A checkpoint is taken at the start of a rollout (after the previous gradient steps and, for StaQ, after the
policy update that was due: never inside one), every ``every_steps`` environment steps or ``every_seconds``
seconds, and when the process gets SIGTERM or SIGINT: the signal is held until that point, the checkpoint is
written, and :class:`Preempted` (a ``SystemExit`` whose code is 128 + the signal's number, as a shell reports a
process killed by it) ends ``learn()``; a second signal of the same kind while it waits stops at once. Each
checkpoint is a folder ``step-<num_timesteps>`` written under a temporary name and renamed when complete; the
latest ``keep`` are kept. A ``kill -9`` loses the steps since the last one.

Resuming: build the model, its environments and callbacks exactly as the first time (same seed, same
arguments), and call ``learn()`` with the same total budget and a ``ResumableCheckpoint`` on the same folder.
At ``on_training_start`` it loads the latest checkpoint into the objects in place, so ``learn()`` goes on from
that step (a finished run's final checkpoint, with ``save_on_end``, makes it return at once)::

    env = make_vec_env("CartPole-v1", seed=0)
    model = StaQ("MlpPolicy", env, seed=0)
    model.learn(1_000_000, callback=[ResumableCheckpoint("runs/cartpole/checkpoints"), eval_callback])

Run the same script again after a preemption and it continues where the last checkpoint left it. With RL-Zoo::

    python -m rl_zoo3.train --algo staq --env CartPole-v1 --hyperparams \\
        "callback:[{'staq_sb3.resume.ResumableCheckpoint': {'path': 'checkpoints'}}]"

(each zoo invocation writes a new ``CartPole-v1_<n>`` folder; the resumed one holds the whole history).

**Exactness.** The continuation computes what the uninterrupted run would have, bit for bit, on the same
machine with the same torch thread settings (``torch.set_num_threads`` / ``OMP_NUM_THREADS``) and library
versions: one thread is the setting the tests and the benchmark use. StaQ's worker thread changes when things are
computed, not what (its auto setting is timed afresh after a resume and may decide otherwise; only its
``train/overlap`` log lines then differ). What cannot be restored, and is not: wall-clock values
(``time/fps``, ``time/time_elapsed``), TensorBoard event files (a resumed run adds a new one; the steps between
the checkpoint and the stop appear twice), callbacks' non-data attributes (a progress bar restarts), and
environments whose state cannot be copied: a checkpoint of, e.g., a Box2D env (LunarLander) is refused naming
the attribute, unless ``env_state="reset"``, which resets those environments on resume (the run goes on from a
new episode: valid, not identical).

Supported: SB3's off-policy algorithms (StaQ, MDQN, DQN, SAC, ...) on ``DummyVecEnv`` (and VecEnv wrappers over
it: ``VecNormalize``, ``VecFrameStack``, ...). On-policy algorithms and ``SubprocVecEnv`` are refused at
``on_training_start``. Checkpoints unpickle (as SB3's model and buffer files do): load only your own.
"""

from __future__ import annotations

import copy
import io
import json
import os
import pickle
import random
import shutil
import signal
import sys
import threading
import time
import uuid
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from types import FrameType
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    EvalCallback,
    EventCallback,
    ProgressBarCallback,
)
from stable_baselines3.common.logger import CSVOutputFormat, HumanOutputFormat, JSONOutputFormat
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

__all__ = ["Preempted", "ResumableCheckpoint", "UncapturableState", "latest_checkpoint", "list_checkpoints"]

FORMAT_VERSION = 1
MODEL_FILE = "model.zip"
BUFFER_FILE = "replay_buffer.pkl"
STATE_FILE = "state.pkl"
META_FILE = "meta.json"
PREFIX = "step-"

_PLAIN_SCALARS = (bool, int, float, complex, str, bytes, type(None), np.generic)
_CALLBACK_LINKS = ("model", "training_env", "logger", "parent", "locals", "globals", "callbacks", "callback")
_CALLBACK_PATHS = ("log_path", "best_model_save_path", "save_path")
"""Where a callback writes: the current process's paths, not the checkpoint's (RL-Zoo makes a new folder)."""
_MODEL_KEEP = (
    "observation_space",
    "action_space",
    "n_envs",
    "device",
    "start_time",
    "_num_timesteps_at_start",
    "_total_timesteps",
    "verbose",
    "tensorboard_log",
    "overlap_acting",
    "overlap_targets",
)
"""Saved model attributes not restored: spaces (their generators are), the device, this ``learn()``'s budget,
wall-clock bookkeeping, what only changes printing, and StaQ's worker settings (when things are computed, not
what)."""
_UNCHECKED_ARGUMENTS = (
    "self",
    "env",
    "seed",
    "verbose",
    "tensorboard_log",
    "device",
    "_init_setup_model",
    "overlap_acting",
    "overlap_targets",
)
"""Constructor arguments a resume may change: none of them changes what the run computes after the restore
(StaQ's worker settings, ``overlap_*``, keep the resumed process's values)."""


class Preempted(SystemExit):
    """``learn()`` stopped by a signal after its checkpoint was written: rerun the same training to resume.

    A ``SystemExit``: uncaught, the process exits with :attr:`code` = 128 + the signal number (143 for SIGTERM,
    130 for SIGINT) and no traceback; RL-Zoo's ``KeyboardInterrupt`` handler does not swallow it.

    :param signum: the signal
    :param checkpoint: the folder written
    :param num_timesteps: the step it holds
    """

    def __init__(self, signum: int, checkpoint: Path, num_timesteps: int) -> None:
        super().__init__(128 + signum)
        self.signum, self.checkpoint, self.num_timesteps = signum, checkpoint, num_timesteps

    def __str__(self) -> str:
        return (
            f"stopped by {signal.Signals(self.signum).name} at step {self.num_timesteps}; checkpoint "
            f"{self.checkpoint}: run the same training again to resume"
        )


class UncapturableState(ValueError):
    """An environment holds state a checkpoint cannot copy (named in the message)."""


# -- what a checkpoint holds of generic objects --------------------------------------------------------------
def _is_plain(value: Any, depth: int = 0) -> bool:
    """Numbers, strings, arrays and containers of them: data that ``copy.deepcopy`` reproduces exactly."""
    if depth > 8:
        return False
    if isinstance(value, _PLAIN_SCALARS) or (isinstance(value, np.ndarray) and value.dtype != object):
        return True
    if isinstance(value, (list, tuple, deque, set, frozenset)):
        return all(_is_plain(v, depth + 1) for v in value)
    if isinstance(value, dict):
        return all(_is_plain(k, depth + 1) and _is_plain(v, depth + 1) for k, v in value.items())
    return False


def _generator_state(generator: Any) -> Any:
    if isinstance(generator, np.random.Generator):
        return ("generator", copy.deepcopy(generator.bit_generator.state))
    if isinstance(generator, np.random.RandomState):
        return ("random_state", generator.get_state())
    return ("random", generator.getstate())


def _new_generator(state: Any) -> Any:
    kind, value = state
    if kind == "generator":
        return np.random.Generator(getattr(np.random, value["bit_generator"])())
    return np.random.RandomState() if kind == "random_state" else random.Random()


def _set_generator_state(generator: Any, state: Any) -> None:
    kind, value = state
    if kind == "generator":
        generator.bit_generator.state = value
    elif kind == "random_state":
        generator.set_state(value)
    else:
        generator.setstate(value)


def _spaces_of(space: gym.spaces.Space) -> Iterator[gym.spaces.Space]:
    yield space
    subspaces = getattr(space, "spaces", None)
    if isinstance(subspaces, dict):
        subspaces = list(subspaces.values())
    for sub in subspaces or ():
        if isinstance(sub, gym.spaces.Space):
            yield from _spaces_of(sub)


def _space_state(space: gym.spaces.Space) -> list[Any]:
    """The generators of a space and its subspaces (None where a generator was never made)."""
    return [None if s._np_random is None else _generator_state(s._np_random) for s in _spaces_of(space)]


def _set_space_state(space: gym.spaces.Space, state: list[Any]) -> None:
    for s, value in zip(_spaces_of(space), state, strict=True):
        if value is None:
            s._np_random = None
        else:
            if s._np_random is None:
                s._np_random = _new_generator(value)
            _set_generator_state(s._np_random, value)


def _static(value: Any) -> bool:
    """Attributes that never change while an env runs, or that a run does not depend on (rendering)."""
    name = type(value).__name__
    return isinstance(value, (gym.envs.registration.EnvSpec, io.IOBase)) or name in (
        "MjModel",
        "MujocoRenderer",
        "Surface",
        "Clock",
        "Font",
    )


def _capture_object(obj: Any, where: str, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """State of one env layer: its data attributes copied, generators and spaces' generators by state,
    MuJoCo's ``MjData`` by ``mj_getState``; links to other layers and static attributes left out.

    :raises UncapturableState: an attribute that is none of these and cannot be deep-copied
    """
    state: dict[str, Any] = {}
    for name, value in vars(obj).items():
        if name in skip or _static(value) or isinstance(value, (gym.Env, VecEnv)):
            continue
        if isinstance(value, gym.spaces.Space):
            state[name] = ("space", _space_state(value))
        elif isinstance(value, (np.random.Generator, np.random.RandomState, random.Random)):
            state[name] = ("rng", _generator_state(value))
        elif type(value).__name__ == "MjData":
            import mujoco

            model = obj.model
            spec = mujoco.mjtState.mjSTATE_INTEGRATION
            buffer = np.empty(mujoco.mj_stateSize(model, spec), dtype=np.float64)
            mujoco.mj_getState(model, value, buffer, spec)
            state[name] = ("mjdata", buffer)
        elif _is_plain(value):
            state[name] = ("value", copy.deepcopy(value))
        else:
            try:
                state[name] = ("value", copy.deepcopy(value))
            except Exception as error:
                raise UncapturableState(
                    f"{where}.{name} ({type(value).__module__}.{type(value).__qualname__}) cannot be copied into a "
                    f"checkpoint ({type(error).__name__}: {error}); use env_state='reset' to resume such envs from "
                    "a new episode"
                ) from error
    return state


def _restore_object(obj: Any, state: dict[str, Any]) -> None:
    for name, (kind, value) in state.items():
        if kind == "space":
            _set_space_state(getattr(obj, name), value)
        elif kind == "rng":
            generator = getattr(obj, name, None)
            if generator is None:  # not made yet in this process (an env not reset yet)
                generator = _new_generator(value)
                setattr(obj, name, generator)
            _set_generator_state(generator, value)
        elif kind == "mjdata":
            import mujoco

            mujoco.mj_setState(obj.model, getattr(obj, name), value, mujoco.mjtState.mjSTATE_INTEGRATION)
        else:
            setattr(obj, name, copy.deepcopy(value))


def _env_layers(env: gym.Env) -> Iterator[gym.Env]:
    while True:
        yield env
        if not isinstance(env, gym.Wrapper):
            return
        env = env.env


def _file_content(handle: Any) -> bytes | None:
    """What a writer has put in its regular file so far (None: not a regular file)."""
    try:
        handle.flush()
        fd = handle.fileno()
        if not os.path.isfile(handle.name) or not os.path.samefile(handle.name, f"/proc/self/fd/{fd}"):
            return None
    except (AttributeError, OSError, ValueError, TypeError):
        return None
    with open(handle.name, "rb") as f:
        return f.read(os.lseek(fd, 0, os.SEEK_CUR))


def _rewrite(handle: Any, content: bytes) -> None:
    """Make a writer's file hold ``content`` and go on after it."""
    handle.flush()
    handle.seek(0)
    handle.truncate()
    handle.write(content.decode() if isinstance(handle, io.TextIOBase) else content)
    handle.flush()


def _capture_gym_env(env: gym.Env, where: str, env_state: str) -> dict[str, Any]:
    layers: list[Any] = []
    for layer in _env_layers(env):
        name = f"{where}[{type(layer).__name__}]"
        try:
            skip = ("results_writer",) if isinstance(layer, Monitor) else ()
            state = _capture_object(layer, name, skip=skip)
        except UncapturableState:
            if env_state != "reset":
                raise
            return {"reset": True, "layers": None}
        if isinstance(layer, Monitor) and layer.results_writer is not None:
            state["results_writer"] = ("file", _file_content(layer.results_writer.file_handler))
        layers.append((type(layer).__qualname__, state))
    return {"reset": False, "layers": layers}


def _restore_gym_env(env: gym.Env, saved: dict[str, Any], where: str) -> None:
    layers = list(_env_layers(env))
    names = [type(layer).__qualname__ for layer in layers]
    if [name for name, _ in saved["layers"]] != names:
        raise ValueError(
            f"{where} is not the checkpoint's: wrappers {names}, the checkpoint's {[n for n, _ in saved['layers']]}"
        )
    for layer, (_, state) in zip(layers, saved["layers"], strict=True):
        state = dict(state)
        _, content = state.pop("results_writer", (None, None))
        _restore_object(layer, state)
        if content is not None and isinstance(layer, Monitor) and layer.results_writer is not None:
            _rewrite(layer.results_writer.file_handler, content)


def capture_vec_env(venv: VecEnv, where: str, env_state: str = "exact") -> dict[str, Any]:
    """State of a ``DummyVecEnv`` (or VecEnv wrappers over one) and of each of its environments.

    :raises UncapturableState: a ``SubprocVecEnv`` or another VecEnv whose environments are out of reach, or an
        environment attribute that cannot be copied (unless ``env_state="reset"``)
    """
    wrappers: list[Any] = []
    while isinstance(venv, VecEnvWrapper):
        name = f"{where}[{type(venv).__name__}]"
        wrappers.append((type(venv).__qualname__, _capture_object(venv, name, ("venv", "class_attributes"))))
        venv = venv.venv
    if not isinstance(venv, DummyVecEnv):
        raise UncapturableState(
            f"{where} is a {type(venv).__name__}: checkpoints reach the environments of a DummyVecEnv only "
            "(vec_env_cls=DummyVecEnv, RL-Zoo's default)"
        )
    base = _capture_object(venv, f"{where}[DummyVecEnv]", ("envs",))
    envs = [_capture_gym_env(env, f"{where}.envs[{i}]", env_state) for i, env in enumerate(venv.envs)]
    return {"wrappers": wrappers, "base": base, "envs": envs}


def restore_vec_env(venv: VecEnv, saved: dict[str, Any], where: str) -> list[int]:
    """Put ``saved`` (:func:`capture_vec_env`) back into ``venv``; returns the indices of envs that were reset."""
    for name, state in saved["wrappers"]:
        if type(venv).__qualname__ != name:
            raise ValueError(f"{where} is not the checkpoint's: {type(venv).__qualname__} where it had {name}")
        _restore_object(venv, state)
        venv = venv.venv
    assert isinstance(venv, DummyVecEnv)
    if len(venv.envs) != len(saved["envs"]):
        raise ValueError(f"{where} has {len(venv.envs)} environments, the checkpoint {len(saved['envs'])}")
    _restore_object(venv, saved["base"])
    reset = []
    for i, (env, env_saved) in enumerate(zip(venv.envs, saved["envs"], strict=True)):
        if env_saved["reset"]:
            reset.append(i)
        else:
            _restore_gym_env(env, env_saved, f"{where}.envs[{i}]")
    return reset


# -- the callback tree -------------------------------------------------------------------------------------
def _callbacks(callback: BaseCallback) -> Iterator[BaseCallback]:
    """Every callback of a tree, depth first, in a fixed order."""
    yield callback
    children: list[Any] = []
    if isinstance(callback, CallbackList):
        children = list(callback.callbacks)
    if isinstance(callback, EventCallback) and callback.callback is not None:
        children.append(callback.callback)
    for name in ("callback_on_new_best", "callback_after_eval"):
        child = getattr(callback, name, None)
        if isinstance(child, BaseCallback) and child not in children:
            children.append(child)
    for child in children:
        yield from _callbacks(child)


def _stateful_callbacks(root: BaseCallback, own: BaseCallback) -> list[BaseCallback]:
    """The callbacks whose state a checkpoint keeps: all but itself and a progress bar (``progress_bar=True``
    may differ between the run and its resume)."""
    return [cb for cb in _callbacks(root) if cb is not own and not isinstance(cb, ProgressBarCallback)]


def _capture_callback(callback: BaseCallback, where: str, env_state: str) -> dict[str, Any]:
    data: dict[str, Any] = {}
    envs: dict[str, Any] = {}
    for name, value in vars(callback).items():
        if name in _CALLBACK_LINKS or name in _CALLBACK_PATHS:
            continue
        if isinstance(value, VecEnv):
            envs[name] = capture_vec_env(value, f"{where}.{name}", env_state)
        elif _is_plain(value):
            data[name] = copy.deepcopy(value)
    return {"class": type(callback).__qualname__, "data": data, "envs": envs}


# -- signals -------------------------------------------------------------------------------------------------
class _SignalLatch:
    """Holds SIGTERM / SIGINT until the next checkpoint point; a second one of a kind acts at once."""

    def __init__(self, signums: tuple[int, ...]) -> None:
        self.signums = signums
        self.caught: int | None = None
        self._previous: dict[int, Any] = {}

    def install(self) -> None:
        if threading.current_thread() is not threading.main_thread():
            return  # handlers can only be set there: signals then act as they would without the latch
        for signum in self.signums:
            self._previous[signum] = signal.signal(signum, self._handle)

    def uninstall(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.caught == signum or not _in_learn(frame):  # asked twice, or learn() is over (it raised): act now
            self.uninstall()
            signal.raise_signal(signum)
            return
        self.caught = signum
        print(
            f"staq_sb3: {signal.Signals(signum).name} received: a checkpoint is written at the end of this step, "
            "then training stops (send it again to stop at once)",
            file=sys.stderr,
            flush=True,
        )


def _in_learn(frame: FrameType | None) -> bool:
    """Whether an off-policy ``learn()`` is on the stack of ``frame`` (the main thread's, at a signal)."""
    code = OffPolicyAlgorithm.learn.__code__
    while frame is not None:
        if frame.f_code is code:
            return True
        frame = frame.f_back
    return False


# -- the checkpoint folder ---------------------------------------------------------------------------------
def list_checkpoints(path: str | os.PathLike[str]) -> list[Path]:
    """The complete checkpoints under ``path``, oldest first (a folder ``step-N`` with its ``meta.json``)."""
    root = Path(path)
    if not root.is_dir():
        return []
    found = []
    for folder in root.glob(f"{PREFIX}*"):
        step = folder.name[len(PREFIX) :]
        if step.isdigit() and (folder / META_FILE).is_file():
            found.append((int(step), folder))
    return [folder for _, folder in sorted(found)]


def latest_checkpoint(path: str | os.PathLike[str]) -> Path | None:
    """The newest complete checkpoint under ``path``, or None."""
    found = list_checkpoints(path)
    return found[-1] if found else None


def read_meta(checkpoint: str | os.PathLike[str]) -> dict[str, Any]:
    """A checkpoint's ``meta.json``: ``num_timesteps``, ``algorithm``, ``bytes``, versions, ``written_at``."""
    return json.loads((Path(checkpoint) / META_FILE).read_text())


def _sha256(path: Path) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _damage(checkpoint: Path) -> str | None:
    """What is wrong with a checkpoint's files (a missing one, another size or SHA-256 than written), or None."""
    try:
        meta = read_meta(checkpoint)
    except (OSError, ValueError) as error:
        return f"meta.json unreadable: {error}"
    for name, entry in (meta.get("files") or {}).items():
        file = checkpoint / name
        if not file.is_file():
            return f"{name} is missing"
        if file.stat().st_size != entry["bytes"] or _sha256(file) != entry["sha256"]:
            return f"{name} is not the file written (size or SHA-256)"
    return None


def _fsync_tree(folder: Path) -> None:
    for file in folder.iterdir():
        with open(file, "rb") as f:
            os.fsync(f.fileno())
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class ResumableCheckpoint(BaseCallback):
    """Checkpoints from which ``learn()`` resumes exactly (see the module docstring).

    :param path: folder of the checkpoints (created); a training started with checkpoints there resumes from
        the newest one.
    :param every_steps: environment steps between checkpoints (``num_timesteps``; 0: none by steps).
    :param every_seconds: wall-clock seconds between checkpoints (0: none by time).
    :param keep: how many checkpoints to keep (>= 1; the oldest go once a newer one is complete).
    :param signals: signals that write a checkpoint and stop training (empty: none is caught).
    :param save_on_end: also write one when training ends, so that resuming a finished run returns at once.
    :param env_state: ``"exact"``: refuse environments whose state cannot be copied; ``"reset"``: reset those on
        resume (the continuation starts a new episode there).
    :param rewind_stdout: when standard output is a regular file (a job's log), cut it at resume back to where
        it was at the checkpoint, so that the log reads as the uninterrupted run's. Leave False on a terminal.
    :param verbose: 1: a line on stderr for every checkpoint written and for a resume.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        every_steps: int = 25_000,
        every_seconds: float = 600.0,
        keep: int = 2,
        signals: tuple[int, ...] = (signal.SIGTERM, signal.SIGINT),
        save_on_end: bool = False,
        env_state: Literal["exact", "reset"] = "exact",
        rewind_stdout: bool = False,
        verbose: int = 1,
    ) -> None:
        super().__init__(verbose)
        for name, value in (("every_steps", every_steps), ("every_seconds", every_seconds)):
            if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name}={value!r} is invalid: expected a number >= 0 (0: never)")
        if not isinstance(keep, int) or isinstance(keep, bool) or keep < 1:
            raise ValueError(f"keep={keep!r} is invalid: expected an integer >= 1")
        if env_state not in ("exact", "reset"):
            raise ValueError(f"env_state={env_state!r} is invalid: expected 'exact' or 'reset'")
        self.path = Path(path)
        self.every_steps = int(every_steps)
        self.every_seconds = float(every_seconds)
        self.keep = keep
        self.save_on_end = save_on_end
        self.env_state = env_state
        self.rewind_stdout = rewind_stdout
        self.resumed_from: Path | None = None
        self._latch = _SignalLatch(tuple(signals))
        self._root: BaseCallback | None = None
        self._last_step = 0
        self._written: tuple[int, Path] | None = None  # the step and folder of the checkpoint written or resumed last
        self._last_time = time.monotonic()
        self._ended = False

    # -- SB3 hooks ---------------------------------------------------------------------------------------------
    def _on_training_start(self) -> None:
        if not isinstance(self.model, OffPolicyAlgorithm):
            raise TypeError(
                f"ResumableCheckpoint supports SB3's off-policy algorithms; {type(self.model).__name__} is not one "
                "(its rollouts have no step at which a checkpoint holds the whole run)"
            )
        root = self.locals.get("callback")
        self._root = root if isinstance(root, BaseCallback) else self
        self._ended = False
        for leftover in self.path.glob(".tmp-*") if self.path.is_dir() else ():  # a write that was killed
            shutil.rmtree(leftover, ignore_errors=True)
        for checkpoint in reversed(list_checkpoints(self.path)):
            problem = _damage(checkpoint)
            if problem is None:
                self._restore(checkpoint)
                break
            print(f"staq_sb3: resume: {checkpoint} is damaged ({problem}); trying the one before", file=sys.stderr)
        self._last_step, self._last_time = self.model.num_timesteps, time.monotonic()
        self._latch.uninstall()
        self._latch.caught = None
        self._latch.install()

    def _on_rollout_start(self) -> None:
        signum = self._latch.caught
        due_steps = self.every_steps and self.model.num_timesteps - self._last_step >= self.every_steps
        due_time = self.every_seconds and time.monotonic() - self._last_time >= self.every_seconds
        if signum is None and not (due_steps or due_time):
            return
        if self._written is not None and self._written[0] == self.model.num_timesteps:
            written = self._written[1]  # this step's checkpoint exists (just written, or just resumed from)
            self._last_step, self._last_time = self.model.num_timesteps, time.monotonic()
        else:
            written = self.save()
        if signum is not None:
            self._latch.uninstall()
            raise Preempted(signum, written or self.path, self.model.num_timesteps)

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if self._ended:  # RL-Zoo calls its first callback's on_training_end a second time
            return
        self._ended = True
        self._latch.uninstall()
        signum, self._latch.caught = self._latch.caught, None
        if (self.save_on_end or signum is not None) and self.model.num_timesteps != self._last_step:
            written = self.save()
        else:
            written = self._written[1] if self._written is not None else None
        if signum is not None:  # it came at the last step: the run is complete, and was asked to stop
            raise Preempted(signum, written or self.path, self.model.num_timesteps)

    # -- writing -------------------------------------------------------------------------------------------
    def save(self) -> Path:
        """Write a checkpoint of the run as it is now (at a rollout's start) and drop the oldest beyond ``keep``."""
        model = self.model
        self.path.mkdir(parents=True, exist_ok=True)
        target = self.path / f"{PREFIX}{model.num_timesteps:012d}"
        tmp = self.path / f".tmp-{uuid.uuid4().hex}"
        tmp.mkdir()
        try:
            state = self._capture()
            model.save(tmp / MODEL_FILE)
            model.save_replay_buffer(tmp / BUFFER_FILE)
            with open(tmp / STATE_FILE, "wb") as f:
                pickle.dump(state, f, protocol=pickle.HIGHEST_PROTOCOL)
            files = {file.name: {"bytes": file.stat().st_size, "sha256": _sha256(file)} for file in tmp.iterdir()}
            size = sum(entry["bytes"] for entry in files.values())
            meta = {
                "files": files,
                "format": FORMAT_VERSION,
                "num_timesteps": int(model.num_timesteps),
                "algorithm": type(model).__qualname__,
                "bytes": size,
                "written_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "versions": _versions(),
            }
            (tmp / META_FILE).write_text(json.dumps(meta, indent=2))
            _fsync_tree(tmp)
            if target.exists():
                shutil.rmtree(target)
            os.rename(tmp, target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        for old in list_checkpoints(self.path)[: -self.keep]:
            shutil.rmtree(old, ignore_errors=True)
        self._last_step, self._last_time = model.num_timesteps, time.monotonic()
        self._written = (model.num_timesteps, target)
        if self.verbose >= 1:
            print(
                f"staq_sb3: checkpoint at step {model.num_timesteps}: {target} ({size / 1e6:.1f} MB)", file=sys.stderr
            )
        return target

    def _capture(self) -> dict[str, Any]:
        model = self.model
        assert self._root is not None and model.env is not None
        transient = model._checkpoint_state() if hasattr(model, "_checkpoint_state") else None
        logger = model.logger
        outputs = []
        for output in logger.output_formats:
            handle = getattr(output, "file", None)
            content = None if handle is None or handle in (sys.stdout, sys.stderr) else _file_content(handle)
            outputs.append((type(output).__qualname__, content, list(getattr(output, "keys", []) or [])))
        stdout_offset = None
        if self.rewind_stdout:
            sys.stdout.flush()
            try:
                if os.path.isfile(f"/proc/self/fd/{sys.stdout.fileno()}"):
                    stdout_offset = os.lseek(sys.stdout.fileno(), 0, os.SEEK_END)
            except (OSError, ValueError, io.UnsupportedOperation):
                stdout_offset = None
        return {
            "rng": {
                "random": random.getstate(),
                "numpy": np.random.get_state(),
                "torch": th.get_rng_state(),
                "cuda": th.cuda.get_rng_state_all() if th.cuda.is_initialized() else None,
            },
            "spaces": {
                "action": _space_state(model.action_space),
                "observation": _space_state(model.observation_space),
            },
            "env": capture_vec_env(model.env, "training env", self.env_state),
            "callbacks": [
                _capture_callback(cb, f"callback {i} ({type(cb).__name__})", self.env_state)
                for i, cb in enumerate(_stateful_callbacks(self._root, self))
            ],
            "logger": {
                "name_to_value": dict(logger.name_to_value),
                "name_to_count": dict(logger.name_to_count),
                "name_to_excluded": dict(logger.name_to_excluded),
                "outputs": outputs,
            },
            "transient": transient,
            "stdout_offset": stdout_offset,
        }

    # -- reading -------------------------------------------------------------------------------------------
    def _restore(self, checkpoint: Path) -> None:
        model = self.model
        meta = read_meta(checkpoint)
        if meta.get("format") != FORMAT_VERSION:
            raise ValueError(f"{checkpoint} is a checkpoint of format {meta.get('format')}, not {FORMAT_VERSION}")
        if meta.get("algorithm") != type(model).__qualname__:
            raise ValueError(f"{checkpoint} holds a {meta.get('algorithm')}, not a {type(model).__qualname__}")
        if meta.get("versions") != _versions():
            print(
                f"staq_sb3: resume: {checkpoint} was written under {meta.get('versions')}, this process runs "
                f"{_versions()}: the continuation is a valid run, but not bit for bit the uninterrupted one",
                file=sys.stderr,
            )
        data, params, _ = load_from_zip_file(checkpoint / MODEL_FILE, device=model.device)
        assert data is not None
        _check_same_configuration(model, data, checkpoint)
        with open(checkpoint / STATE_FILE, "rb") as f:
            state = pickle.load(f)
        assert self._root is not None
        callbacks = _stateful_callbacks(self._root, self)
        saved_classes = [entry["class"] for entry in state["callbacks"]]
        if [type(cb).__qualname__ for cb in callbacks] != saved_classes:
            raise ValueError(
                f"the callbacks of this learn() are not those of the checkpoint {checkpoint}: "
                f"{[type(cb).__qualname__ for cb in callbacks]}, the checkpoint's {saved_classes}"
            )
        # the model: every saved attribute (counters, schedules, last observation, episode statistics), then
        # the networks and the optimiser, then the replay buffer (StaQ: its cache, checked against the stack)
        for key, value in data.items():
            if key not in _MODEL_KEEP:
                setattr(model, key, value)
        model.set_parameters(params, exact_match=True, device=model.device)
        model.load_replay_buffer(checkpoint / BUFFER_FILE)
        model._num_timesteps_at_start = model.num_timesteps  # fps from here on
        assert model.env is not None
        reset = restore_vec_env(model.env, state["env"], "training env")
        if reset:  # env_state="reset": those environments start a new episode
            obs = model.env.reset()
            model._last_obs = obs
            model._last_episode_starts = np.ones((model.env.num_envs,), dtype=bool)
            print(
                f"staq_sb3: resume: the state of training environments {reset} was not saved (env_state='reset'): "
                "they start a new episode, so this is not the same run from here on",
                file=sys.stderr,
            )
        for cb, entry in zip(callbacks, state["callbacks"], strict=True):
            for name, value in entry["data"].items():
                setattr(cb, name, copy.deepcopy(value))
            for name, env_state in entry["envs"].items():
                restore_vec_env(getattr(cb, name), env_state, f"{type(cb).__name__}.{name}")
            if isinstance(cb, EvalCallback) and cb.log_path is not None and cb.evaluations_timesteps:
                # as EvalCallback writes it: a run resumed after its last evaluation still has the file
                extra = {"successes": cb.evaluations_successes} if cb.evaluations_successes else {}
                os.makedirs(os.path.dirname(cb.log_path) or ".", exist_ok=True)
                np.savez(
                    cb.log_path,
                    timesteps=cb.evaluations_timesteps,
                    results=cb.evaluations_results,
                    ep_lengths=cb.evaluations_length,
                    **extra,
                )
        _set_space_state(model.action_space, state["spaces"]["action"])
        _set_space_state(model.observation_space, state["spaces"]["observation"])
        logger = model.logger
        logger.name_to_value.clear()
        logger.name_to_value.update(state["logger"]["name_to_value"])
        logger.name_to_count.clear()
        logger.name_to_count.update(state["logger"]["name_to_count"])
        logger.name_to_excluded.clear()
        logger.name_to_excluded.update(state["logger"]["name_to_excluded"])
        for output, (name, content, keys) in zip(logger.output_formats, state["logger"]["outputs"], strict=False):
            if type(output).__qualname__ != name or content is None:
                continue
            if isinstance(output, (CSVOutputFormat, HumanOutputFormat, JSONOutputFormat)):
                _rewrite(output.file, content)
                if isinstance(output, CSVOutputFormat):
                    output.keys = list(keys)
        if state["transient"] is not None and hasattr(model, "_restore_checkpoint_state"):
            model._restore_checkpoint_state(state["transient"])
        if self.rewind_stdout and state["stdout_offset"] is not None:
            sys.stdout.flush()
            fd = sys.stdout.fileno()
            if os.path.isfile(f"/proc/self/fd/{fd}") and os.lseek(fd, 0, os.SEEK_END) >= state["stdout_offset"]:
                os.ftruncate(fd, state["stdout_offset"])
                os.lseek(fd, state["stdout_offset"], os.SEEK_SET)
        rng = state["rng"]
        random.setstate(rng["random"])
        np.random.set_state(rng["numpy"])
        th.set_rng_state(rng["torch"])
        if rng["cuda"] is not None and th.cuda.is_available():
            th.cuda.set_rng_state_all(rng["cuda"])
        self.resumed_from = checkpoint
        self._written = (model.num_timesteps, checkpoint)
        if self.verbose >= 1:
            print(f"staq_sb3: resumed from {checkpoint} at step {model.num_timesteps}", file=sys.stderr, flush=True)


def _check_same_configuration(model: Any, data: dict[str, Any], checkpoint: Path) -> None:
    """Refuse a checkpoint of another configuration: every constructor argument saved as a plain value must
    equal the model's (a resume continues the same run)."""
    import inspect

    names = [n for n in inspect.signature(type(model).__init__).parameters if n not in _UNCHECKED_ARGUMENTS]
    differences = []
    for name in names:
        if name in data and hasattr(model, name):
            saved, current = data[name], getattr(model, name)
            comparable = (_is_plain(saved) and _is_plain(current)) or " at 0x" not in repr(saved) + repr(current)
            if comparable and repr(saved) != repr(current):
                differences.append(f"{name}={current!r} (the checkpoint's: {saved!r})")
    if getattr(model, "n_envs", None) != data.get("n_envs"):
        differences.append(f"n_envs={model.n_envs} (the checkpoint's: {data.get('n_envs')})")
    if differences:
        raise ValueError(
            f"{checkpoint} is a checkpoint of another configuration: {'; '.join(differences)}. Resume with the "
            "arguments it was written with, or start in another folder"
        )


def _versions() -> dict[str, str]:
    import stable_baselines3

    import staq_sb3

    return {
        "staq_sb3": staq_sb3.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": th.__version__,
        "numpy": np.__version__,
        "python": sys.version.split()[0],
    }
