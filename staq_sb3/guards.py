"""What reaches a model from outside is checked where it enters: environment steps, ``predict`` inputs, replay buffers.

:class:`DataGuards` is a mixin of SB3 off-policy algorithms (StaQ and MDQN put it before the SB3 class in their bases):

- a NaN or inf reward, observation or final observation (``infos[i]["terminal_observation"]``) from the
  environment raises a ``ValueError`` naming it, the env index and the step, *before* the step is stored
  in the replay buffer (so the networks, the buffer and the cached logits stay finite and the model can be
  saved); the first observation after a reset is checked when ``learn()`` starts;
- ``predict`` refuses a non-finite observation (a ``ValueError``) instead of acting on it;
- a finite reward that the critic would see as inf or NaN once scaled (``reward_scale * reward`` in float32)
  raises the same kind of ``ValueError``, naming the reward, the scale and the step;
- ``load`` checks that the file is a model of the class (a ``ValueError`` otherwise) and passes every keyword
  override through the constructor's rules before anything is built (a ``memory_size`` other than the file's
  is refused, naming both), then the loaded values of the class's own arguments;
- ``load_replay_buffer`` loads the pickle into a local, compares its class, action count, observation
  shape and dtype and number of envs with the model's, and only then replaces the model's buffer: a refused
  buffer leaves the model's own untouched.

What loading trusts: SB3's ``load`` unpickles (``cloudpickle``) the non-tensor parts of a model file (schedules,
spaces, classes) and ``load_replay_buffer`` unpickles the whole buffer before any check can run; tensors are read
with ``torch.load(weights_only=True)``. Load only files you trust, as with SB3 itself.

The per-step check is a few ``np.isfinite`` calls on arrays of ``n_envs`` rows (its cost beside a
``learn()`` step is a row of ``python -m benchmark.throughput --only checks``). SB3's ``VecCheckNan`` wrapper
checks actions as well, and tells where a NaN came from; it does not see final observations.
"""

from __future__ import annotations

import contextlib
import copy
import json
import pathlib
import zipfile
from collections.abc import Iterator
from typing import Any, ClassVar, Literal, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import get_obs_shape
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.vec_env import VecEnv, VecNormalize
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer
from torch import nn

from staq_sb3.validation import OFF_POLICY_ARGUMENTS, Rule, invalid

SelfGuarded = TypeVar("SelfGuarded", bound="DataGuards")

ObservationStatistics = None | Literal["live"] | tuple[Any, ...]
"""What a ``VecNormalize`` wrapper's observations depend on: None (no observation normalisation), ``"live"``
(statistics updated at every step: ``training=True``), or a snapshot of the frozen statistics."""


def observation_statistics(env: VecNormalize | None) -> ObservationStatistics:
    """The observation statistics ``env`` normalises with (see :data:`ObservationStatistics`); compared with
    ``==`` to tell whether logits computed under them are still those of now."""
    if env is None or not env.norm_obs:
        return None
    if env.training:
        return "live"
    rms = env.obs_rms if isinstance(env.obs_rms, dict) else {"": env.obs_rms}

    def frozen(r: RunningMeanStd) -> tuple[Any, ...]:
        return (np.asarray(r.mean).tobytes(), np.asarray(r.var).tobytes(), float(r.count))

    keys = tuple(getattr(env, "norm_obs_keys", None) or ())
    return (keys, float(env.clip_obs), float(env.epsilon), tuple((k, frozen(r)) for k, r in sorted(rms.items())))


def check_optimizer_state(optimizer: th.optim.Optimizer, state: dict[str, Any]) -> None:
    """Refuse (``ValueError``) an optimizer state of other parameter groups, or whose per-parameter tensors
    (Adam's moments, ...) have other shapes than the parameters', before anything is written."""
    groups, saved = optimizer.param_groups, state.get("param_groups", [])
    sizes, saved_sizes = [len(g["params"]) for g in groups], [len(g["params"]) for g in saved]
    if sizes != saved_sizes:
        raise ValueError(
            f"the optimizer state does not fit this model: parameter groups of {saved_sizes} tensors, "
            f"this model's have {sizes}"
        )
    params = [p for g in groups for p in g["params"]]
    ids = [i for g in saved for i in g["params"]]
    for index, entries in state.get("state", {}).items():
        if index not in ids:
            raise ValueError(
                f"the optimizer state does not fit this model: state of parameter {index}, not in its groups"
            )
        param = params[ids.index(index)]
        for key, value in entries.items():
            if isinstance(value, th.Tensor) and value.dim() > 0 and value.shape != param.shape:
                raise ValueError(
                    f"the optimizer state does not fit this model: {key} of parameter {index} has shape "
                    f"{tuple(value.shape)}, the parameter {tuple(param.shape)}"
                )


@contextlib.contextmanager
def restored_on_error(*objects: nn.Module | th.optim.Optimizer) -> Iterator[None]:
    """If the block raises (any exception, KeyboardInterrupt included), every object's state dict is put back."""
    saved = [copy.deepcopy(o.state_dict()) for o in objects]
    try:
        yield
    except BaseException:
        for o, state in zip(objects, saved, strict=True):
            o.load_state_dict(state)
        raise


def saved_data(path: str | pathlib.Path, algorithm: str, keys: tuple[str, ...]) -> dict[str, Any]:
    """The ``data`` of an SB3 save file (the JSON part), after checking that it is a model of ``algorithm``.

    :raises FileNotFoundError: nothing at ``path`` (nor at ``path.zip``).
    :raises ValueError: not an SB3 save file, or one without ``keys`` (another algorithm's).
    """
    path = pathlib.Path(path)
    if not path.exists() and path.with_suffix(".zip").exists():
        path = path.with_suffix(".zip")
    if not path.exists():
        raise FileNotFoundError(f"no {algorithm} model at {path}")
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(f"{path} is not a {algorithm} model (not an SB3 save file: {error})") from error
    missing = [key for key in keys if key not in data]
    if missing:
        raise ValueError(f"{path} is an SB3 save file but not a {algorithm} model (missing {missing})")
    return data


def first_non_finite(name: str, value: Any) -> tuple[str, tuple[int, ...], Any] | None:
    """The first NaN or inf entry of an array (or a dict of arrays) as ``(its name, its index, its value)``.

    None when every entry is finite; integer and boolean arrays are finite. ``name`` is e.g. ``"reward"``;
    the entry's name adds the key and the index: ``"observation['image'][0, 3]"``.
    """
    if isinstance(value, dict):
        for key, item in value.items():
            found = first_non_finite(f"{name}[{key!r}]", item)
            if found is not None:
                return found
        return None
    array = np.asarray(value)
    if array.dtype.kind not in "fc" or np.isfinite(array).all():
        return None
    index = tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])
    entry = f"{name}[{', '.join(map(str, index))}]" if index else name
    return entry, index, array[index].item()


def as_stored(value: Any, space: spaces.Space) -> Any:
    """``value`` in the dtype the replay buffer stores for ``space`` (a Box's dtype; a dict key by key)."""
    if isinstance(space, spaces.Dict) and isinstance(value, dict):
        return {key: as_stored(v, space.spaces[key]) if key in space.spaces else v for key, v in value.items()}
    if isinstance(space, spaces.Box) and np.issubdtype(space.dtype, np.floating):
        with np.errstate(over="ignore", invalid="ignore"):
            return np.asarray(value).astype(space.dtype)
    return value


def check_observation(observation: Any) -> None:
    """``predict``'s input: a ``ValueError`` naming the first NaN or inf entry, if any."""
    found = first_non_finite("observation", observation)
    if found is not None:
        entry, _, value = found
        raise invalid(entry, value, "expected a finite observation (predict refuses NaN and inf)")


class DataGuards:
    """Mixin of an SB3 ``OffPolicyAlgorithm`` (before it in the bases): see the module docstring."""

    _replay_buffer_base: type[ReplayBuffer] = ReplayBuffer
    """What ``load_replay_buffer`` requires when the model has no ``replay_buffer_class`` yet."""
    _rules: ClassVar[dict[str, Rule]] = {}
    """The constructor's rules (:mod:`staq_sb3.validation`), for ``load``'s keyword overrides."""
    _save_keys: tuple[str, ...] = ()
    """Keys that a save file of this class holds (``load`` refuses a file without them)."""
    # set by OffPolicyAlgorithm
    num_timesteps: int
    n_envs: int
    verbose: int
    device: th.device
    env: VecEnv | None
    action_space: spaces.Space
    observation_space: spaces.Space
    replay_buffer: ReplayBuffer | None
    replay_buffer_class: type[ReplayBuffer] | None
    _vec_normalize_env: VecNormalize | None
    _last_obs: Any

    # -- environment steps -----------------------------------------------------------------------
    def _check_step(self, new_obs: Any, reward: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]) -> None:
        """A ``ValueError`` if the values of this step that the replay buffer would store hold a NaN or inf."""
        vec_normalize = self._vec_normalize_env
        if vec_normalize is not None:  # the buffer stores the unnormalised values
            new_obs, reward = vec_normalize.get_original_obs(), vec_normalize.get_original_reward()
        self._refuse_non_finite("reward", "reward", reward, None)
        self._refuse_scaled_overflow(reward, vec_normalize)
        # as the buffer will store them: a float64 value beyond float32's range is inf there
        self._refuse_non_finite("observation", "observation", as_stored(new_obs, self.observation_space), None)
        for i in np.flatnonzero(dones):
            final = infos[i].get("terminal_observation")
            if final is not None:  # as the buffer will store it (a float64 value may be inf in float32)
                stored = as_stored(final, self.observation_space)
                self._refuse_non_finite("final observation", f'infos[{i}]["terminal_observation"]', stored, int(i))

    @property
    def _reward_scale(self) -> float:
        """What the critic multiplies rewards by (StaQ's ``reward_scale``; 1 here)."""
        return 1.0

    def _refuse_scaled_overflow(self, reward: np.ndarray, vec_normalize: VecNormalize | None) -> None:
        """A finite reward the critic would see as inf or NaN: ``reward_scale * reward`` in float32 (the buffer's dtype),
        after VecNormalize's reward normalisation where it applies."""
        seen = np.asarray(reward, dtype=np.float32)
        if vec_normalize is not None and vec_normalize.norm_reward:
            seen = np.asarray(vec_normalize.normalize_reward(seen), dtype=np.float32)
        with np.errstate(over="ignore", invalid="ignore"):
            scaled = seen * np.float32(self._reward_scale)
        bad = np.flatnonzero(~np.isfinite(scaled))
        if bad.size:
            i = int(bad[0])
            raise invalid(
                f"reward[{i}]",
                float(np.asarray(reward).reshape(-1)[i]),
                f"reward_scale={self._reward_scale:g} times it is {float(scaled.reshape(-1)[i])} in float32, what the "
                f"critic would learn from; env index {i}, step {self.num_timesteps} (num_timesteps). Nothing of this "
                "step entered the replay buffer or the networks: the model can be saved (scale the rewards down, "
                "or lower reward_scale)",
            )

    def _refuse_non_finite(self, what: str, name: str, value: Any, env_index: int | None, when: str = "") -> None:
        found = first_non_finite(name, value)
        if found is None:
            return
        entry, index, bad = found
        env_index = index[0] if env_index is None else env_index
        raise invalid(
            entry,
            bad,
            f"expected a finite {what} from the environment; env index {env_index}, step "
            f"{self.num_timesteps} (num_timesteps{when}). Nothing of this step entered the replay buffer or the "
            "networks: the model can be saved (SB3's VecCheckNan wrapper helps find the cause)",
        )

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        self._check_step(new_obs, reward, dones, infos)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)  # type: ignore[misc]

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        result = super()._setup_learn(*args, **kwargs)  # type: ignore[misc]
        # the first observation (of a reset) is stored with the first step: check it before any action
        original = getattr(self, "_last_original_obs", None) if self._vec_normalize_env is not None else None
        first = original if original is not None else self._last_obs
        if first is not None:
            self._refuse_non_finite("observation", "observation", first, None, when=", the first observation")
        return result

    # -- acting ------------------------------------------------------------------------------------
    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``; a NaN or inf in ``observation`` raises a ``ValueError``."""
        check_observation(observation)
        return super().predict(observation, state, episode_start, deterministic)  # type: ignore[misc]

    # -- loading -----------------------------------------------------------------------------------------
    @classmethod
    def load(cls: type[SelfGuarded], path: str | pathlib.Path | Any, env: Any = None, **kwargs: Any) -> SelfGuarded:  # type: ignore[override]
        """SB3's ``load``, after checking the file (a model of this class: ``ValueError`` otherwise) and every keyword
        override with the constructor's rules; then the loaded values of the class's own arguments are checked.

        :raises ValueError: not a model of this class, an override its rule refuses, or a ``memory_size``
            other than the file's (a stack holds exactly its memory size; load the model as saved).
        """
        name = cls.__name__
        data = saved_data(path, name, cls._save_keys) if isinstance(path, (str, pathlib.Path)) else None
        for key, value in list(kwargs.items()):
            if key in cls._rules:
                kwargs[key] = cls._rules[key](key, value)
        if data is not None and "memory_size" in kwargs and "memory_size" in data:
            if kwargs["memory_size"] != data["memory_size"]:
                raise invalid(
                    "memory_size",
                    kwargs["memory_size"],
                    f"the file's model has memory_size={data['memory_size']} (its stack holds exactly that many "
                    f"slots): load it as saved, without memory_size",
                )
        model = super().load(path, env=env, **kwargs)  # type: ignore[misc]
        for key in set(cls._rules) - set(OFF_POLICY_ARGUMENTS):
            if key in model.__dict__:
                cls._rules[key](key, model.__dict__[key])
        return model

    # -- replay buffers ----------------------------------------------------------------------------
    def load_replay_buffer(self, path: str | pathlib.Path | Any, truncate_last_traj: bool = True) -> None:
        """SB3's ``load_replay_buffer``, which replaces the model's buffer only with one that fits the model.

        :raises ValueError: the pickle is not a replay buffer of this model's class, or its action count,
            observation shape or dtype, or number of envs differ from the model's (all differences named);
            the model's own buffer is left as it was.
        """
        buffer = load_from_pkl(path, self.verbose)
        differences = self._replay_buffer_differences(buffer)
        if differences:
            raise invalid(
                "path",
                str(path),
                f"the replay buffer there does not fit this model: {'; '.join(differences)} (the model keeps its own buffer)",
            )
        # as SB3's load_replay_buffer
        if not hasattr(buffer, "handle_timeout_termination"):  # pragma: no cover  (SB3 < 2.1)
            buffer.handle_timeout_termination = False
            buffer.timeouts = np.zeros_like(buffer.dones)
        if isinstance(buffer, HerReplayBuffer):
            assert self.env is not None, "You must pass an environment at load time when using `HerReplayBuffer`"
            buffer.set_env(self.env)
            if truncate_last_traj:
                buffer.truncate_last_trajectory()
        buffer.device = self.device
        self.replay_buffer = buffer

    def _replay_buffer_differences(self, buffer: Any) -> list[str]:
        """What keeps ``buffer`` from being this model's replay buffer (empty: nothing)."""
        required = self.replay_buffer_class or self._replay_buffer_base
        if not isinstance(buffer, required):
            return [f"it holds a {type(buffer).__module__}.{type(buffer).__qualname__}, not a {required.__qualname__}"]
        mine, theirs = self.action_space, buffer.action_space
        checks = [
            ("action space", type(theirs).__name__, type(mine).__name__),
            ("n_actions", getattr(theirs, "n", None), getattr(mine, "n", None)),
            ("observation space", type(buffer.observation_space).__name__, type(self.observation_space).__name__),
            ("observation shape", buffer.obs_shape, get_obs_shape(self.observation_space)),
            ("observation dtype", buffer.observation_space.dtype, self.observation_space.dtype),
            ("n_envs", buffer.n_envs, self.n_envs),
        ]
        return [f"{what} {a} (the model's: {b})" for what, a, b in checks if a != b]
