"""RL-Zoo registration of StaQ and MDQN, their Optuna samplers, and ``python -m staq_sb3.zoo``.

Once ``staq_sb3`` is pip-installed (``pip install .`` or ``pip install -e .``), RL-Zoo's own
commands accept ``--algo staq`` and ``--algo mdqn`` like its built-in algorithms::

    python -m rl_zoo3.train --algo staq --env CartPole-v1 -n 20000 --eval-freq 5000
    python -m rl_zoo3.enjoy --algo staq --env CartPole-v1 --folder logs/ -n 500 --no-render
    python -m rl_zoo3.train --algo staq --env CartPole-v1 -n 5000 -optimize --n-trials 4 \\
        --sampler tpe --pruner median --storage logs/staq-study.log --study-name staq-cartpole
    rl_zoo3 train --algo mdqn --env Acrobot-v1 -n 5000

How: RL-Zoo has no plugin mechanism, so the installed ``staq_sb3_zoo.pth`` imports the
top-level module ``_staq_sb3_zoo_hook`` at interpreter start; it waits for three rl_zoo3
modules to be imported and calls :func:`patch_module` right after each one's own code ran:

* ``rl_zoo3.utils``: ``ALGOS["staq"] = StaQ``, ``ALGOS["mdqn"] = MDQN`` (so ``--algo`` passes
  argparse's ``choices``), and :func:`staq_sb3.envs.register_envs` (every rl_zoo3 entry point
  imports this module, before ``rl_zoo3.import_envs`` and before any env lookup);
* ``rl_zoo3.hyperparams_opt``: our samplers and converters into ``HYPERPARAMS_SAMPLER`` and
  ``HYPERPARAMS_CONVERTER`` (``-optimize``, ``--trial-id``);
* ``rl_zoo3.exp_manager``: ``ExperimentManager.__init__`` is wrapped so that, for our algorithms
  only and only when no ``config`` (``--conf-file``) is given, ``config`` is our packaged
  ``staq_sb3/hyperparams/<algo>.yml`` instead of ``rl_zoo3/hyperparams/<algo>.yml``, exactly as
  if ``--conf-file`` had been passed. Nothing else of RL-Zoo changes.

Without the ``.pth`` (``STAQ_SB3_NO_ZOO_HOOK=1``, or a source checkout on ``PYTHONPATH``), call
:func:`register` before using rl_zoo3 from Python, or use this module as the command line::

    python -m staq_sb3.zoo train --algo staq --env CartPole-v1    # = rl_zoo3 train, registered

Hyperparameter search (Optuna): ``-optimize`` samples with :func:`sample_staq_params` /
:func:`sample_mdqn_params`. Where the study lives (``--storage``, with ``--study-name``):

* one process: no ``--storage`` (in memory; the report is still written to the log folder);
* several processes on one machine: a journal file, ``--storage logs/staq-study.log``; start
  the same command in several shells (each runs ``--n-trials``; ``--max-total-trials N`` caps
  the total over all of them);
* one machine, SQL: ``--storage sqlite:///logs/staq-study.db`` (locks under many writers);
* several machines: a server RDB URL, ``--storage postgresql://user:pw@host/db`` (needs
  ``pip install psycopg2-binary``; the database must exist, Optuna creates its tables), the same
  command on every machine.

A finished study is reused with ``--storage S --study-name NAME --trial-id N`` (trains with
trial N's params; RL-Zoo ignores ``--trial-id 0``), or from Python with
:func:`load_trial_hyperparams`: ``StaQ("MlpPolicy", env, **load_trial_hyperparams(S, NAME))``.
Both go through :func:`select_trial`: a trial that is not COMPLETE (failed, pruned, running) or
an id the study does not have is refused with the study's valid ids.

The training budget ``-n`` bounds the sampled ``policy_update_interval``: StaQ's first policy
update comes ``learning_starts + policy_update_interval`` steps into training, so the sampler
clamps the interval's range to at most ``n_timesteps - learning_starts`` (with a warning) and
warns when a budget leaves no room for any update (see :func:`sample_staq_params`).

This module imports neither rl_zoo3 nor optuna at import time.
"""

from __future__ import annotations

import functools
import importlib
import inspect
import operator
import os
import sys
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import optuna

Sampler = Callable[["optuna.Trial", int, int, dict], dict[str, Any]]
Converter = Callable[[dict[str, Any]], dict[str, Any]]


# ------------------------------------------------------------------------------
# Optuna samplers (signature of rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER) and converters
# (rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER: trial.params -> constructor kwargs).
# ------------------------------------------------------------------------------


def sample_staq_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Sample StaQ's own knobs; the rest (gamma, buffer, batch, network, ...) comes from the yml.

    Paper values (App. H) are the centre of each range; log-uniform wherever the scale matters.

    - ``learning_rate`` [3e-5, 1e-3] log: paper 1e-4 (Adam on an MSE whose targets scale with
      ``reward_scale``).
    - ``kl_weight`` (eta) [1, 100] log: paper 10-20. With ``tau = tau_bar / log(n)``, ``beta =
      eta / (eta + tau)`` then spans ~0.1 (weak KL, close to SAC) to ~0.999.
    - ``ent_weight_initial`` (scaled entropy tau_bar) [0.1, 5] log: paper 2.0.
    - ``ent_weight_final_ratio`` [0.05, 1] log, ``ent_weight_final = initial * ratio``: paper
      0.4 / 2.0 = 0.2. A ratio (a fixed search space, which TPE models well) rather than a range
      conditioned on the initial value; it keeps ``final <= initial`` by construction.
    - ``epsilon`` (eps-softmax exploration) [0.005, 0.3] log: paper 0.05.
    - ``memory_size`` M [1, 500] log: paper 300. M = 1 is a legitimate point (no KL, discrete
      SAC-like, paper App. F); the weight-corrected memory bound (SPEC Sec. 2) is M > ~265 for
      gamma = 0.99, beta = 0.95, so the range covers far below and beyond it.
    - ``policy_update_interval`` [1000, 10000] log: paper 5000 environment steps per iteration.
      **Clamped to the budget:** when the trial knows its budget (user attributes
      ``n_timesteps`` and ``learning_starts``, which the patched RL-Zoo objective sets from
      ``-n`` and the config), the range is capped at ``n_timesteps - learning_starts`` (its lower
      end too, if needed), so every trial makes at least one policy update; a warning says so.
      From your own Optuna
      loop, ``trial.set_user_attr("n_timesteps", n)`` before sampling does the same.
      Why clamp rather than only warn: RL-Zoo users shrink ``-n`` for quick searches (``-n
      5000`` in the README) and expect each trial's score to measure learning; a trial without
      a policy update scores the initial uniform policy, which is noise to TPE and a wasted
      trial (about 40% of them at ``-n 5000``, all of them at ``-n 1000``). With a budget of
      ``learning_starts + 10000`` or more the paper's range is used unchanged. A budget at or below
      ``learning_starts`` (a smoke run) keeps the range and warns that no trial will update its policy.
    - ``reward_scale`` c [0.3, 300] log: paper 10 (Classic), 1 (Hopper), 200 (MinAtar); it sets
      how large Q is relative to the entropy weight.

    :param trial: the Optuna trial.
    :param n_actions: RL-Zoo's action-noise size (unused: StaQ's actions are discrete).
    :param n_envs: number of training envs (unused).
    :param additional_args: RL-Zoo's extra arguments (unused: no HER for StaQ).
    :return: StaQ constructor kwargs.
    """
    interval_low, interval_high = _policy_update_interval_range(trial, 1000, 10000)
    params = {
        "learning_rate": trial.suggest_float("learning_rate", 3e-5, 1e-3, log=True),
        "kl_weight": trial.suggest_float("kl_weight", 1.0, 100.0, log=True),
        "ent_weight_initial": trial.suggest_float("ent_weight_initial", 0.1, 5.0, log=True),
        "ent_weight_final_ratio": trial.suggest_float("ent_weight_final_ratio", 0.05, 1.0, log=True),
        "epsilon": trial.suggest_float("epsilon", 0.005, 0.3, log=True),
        "memory_size": trial.suggest_int("memory_size", 1, 500, log=True),
        "policy_update_interval": trial.suggest_int("policy_update_interval", interval_low, interval_high, log=True),
        "reward_scale": trial.suggest_float("reward_scale", 0.3, 300.0, log=True),
    }
    hyperparams = convert_staq_params(params)
    trial.set_user_attr("ent_weight_final", hyperparams["ent_weight_final"])
    return hyperparams


def _policy_update_interval_range(trial: optuna.Trial, low: int, high: int) -> tuple[int, int]:
    """``[low, high]`` capped so that ``learning_starts + interval <= n_timesteps`` (see the sampler)."""
    n_timesteps = trial.user_attrs.get("n_timesteps")
    if n_timesteps is None:
        return low, high
    learning_starts = int(trial.user_attrs.get("learning_starts", _staq_default("learning_starts")))
    room = int(n_timesteps) - learning_starts
    if room < 1:  # a smoke run (RL-Zoo's own tests use -n 100): allowed, and said loudly
        warnings.warn(
            f"staq_sb3: NO TRIAL WILL UPDATE ITS POLICY: StaQ's first policy update comes after "
            f"learning_starts={learning_starts} + policy_update_interval (>= 1) steps, more than "
            f"n_timesteps={n_timesteps}; every trial scores the uniform initial policy. Give -n > "
            f"{learning_starts} (or a lower learning_starts) for a search that measures learning",
            UserWarning,
            stacklevel=3,
        )
        return low, high
    if room >= high:
        return low, high
    warnings.warn(
        f"staq_sb3: policy_update_interval is sampled in [{min(low, room)}, {room}] instead of "
        f"[{low}, {high}] so that every trial makes a policy update within n_timesteps={n_timesteps} "
        f"(learning_starts={learning_starts})",
        UserWarning,
        stacklevel=3,
    )
    return min(low, room), room


def _staq_default(name: str) -> Any:
    from staq_sb3.staq import StaQ

    return inspect.signature(StaQ.__init__).parameters[name].default


def convert_staq_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Turn the params of a StaQ trial (``trial.params``) into StaQ constructor kwargs.

    The only derived parameter is ``ent_weight_final = ent_weight_initial *
    ent_weight_final_ratio``; every other param is a constructor argument already.
    """
    hyperparams = dict(sampled_params)
    if "ent_weight_final_ratio" in hyperparams:
        ratio = hyperparams.pop("ent_weight_final_ratio")
        hyperparams["ent_weight_final"] = hyperparams["ent_weight_initial"] * ratio
    return hyperparams


def sample_mdqn_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Sample MDQN: RL-Zoo's DQN search space plus the three Munchausen parameters.

    - ``temperature`` (tau) [0.003, 0.3] log: paper and Vieillard et al. (2020) 0.03.
    - ``alpha`` (Munchausen scaling) [0.5, 1]: paper 0.9 (MuJoCo, MinAtar) and 1.0 (Classic).
    - ``l0`` (lower clip of ``tau * log pi``) [-4, -0.25]: paper -1.

    :return: MDQN constructor kwargs.
    """
    from rl_zoo3.hyperparams_opt import sample_dqn_params

    hyperparams = sample_dqn_params(trial, n_actions, n_envs, additional_args)
    hyperparams["temperature"] = trial.suggest_float("temperature", 0.003, 0.3, log=True)
    hyperparams["alpha"] = trial.suggest_float("alpha", 0.5, 1.0)
    hyperparams["l0"] = trial.suggest_float("l0", -4.0, -0.25)
    return hyperparams


def convert_mdqn_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Turn the params of an MDQN trial into MDQN kwargs (RL-Zoo's DQN conversion; the
    Munchausen params pass through unchanged)."""
    from rl_zoo3.hyperparams_opt import convert_offpolicy_params

    return convert_offpolicy_params(sampled_params)


# ------------------------------------------------------------------------------
# What gets registered
# ------------------------------------------------------------------------------


@dataclass(frozen=True)
class ZooAlgo:
    """One algorithm as RL-Zoo should see it.

    :param algo_class: ``"module:Class"``, imported when rl_zoo3.utils is (lazy).
    :param sampler: Optuna sampler for ``-optimize`` (RL-Zoo's sampler signature).
    :param converter: ``trial.params`` -> constructor kwargs (``--trial-id``).
    :param hyperparams: default hyperparameter file: a file name in ``staq_sb3.hyperparams``, or
        an absolute path.
    """

    algo_class: str
    sampler: Sampler
    converter: Converter
    hyperparams: str


#: The algorithms added to RL-Zoo, by ``--algo`` name.
ZOO_ALGOS: dict[str, ZooAlgo] = {
    "staq": ZooAlgo("staq_sb3.staq:StaQ", sample_staq_params, convert_staq_params, "staq.yml"),
    "mdqn": ZooAlgo("staq_sb3.mdqn:MDQN", sample_mdqn_params, convert_mdqn_params, "mdqn.yml"),
}


def default_hyperparams_file(algo: str) -> str:
    """Path of the yml that RL-Zoo reads for ``--algo algo`` when no ``--conf-file`` is given."""
    name = ZOO_ALGOS[algo].hyperparams
    if os.path.isabs(name):
        return name
    try:
        from importlib.resources import files

        folder = files("staq_sb3.hyperparams")
    except ModuleNotFoundError:  # a source checkout that is not pip-installed
        folder = Path(__file__).resolve().parent.parent / "hyperparams"  # type: ignore[assignment]
    return os.fspath(folder / name)  # type: ignore[call-overload]


# ------------------------------------------------------------------------------
# Patching rl_zoo3 (called by _staq_sb3_zoo_hook right after each module's code ran, or by
# register()). Every patch is idempotent.
# ------------------------------------------------------------------------------


def _fail(strict: bool, message: str, exc: BaseException) -> None:
    if strict:
        raise RuntimeError(message) from exc
    warnings.warn(f"{message}: {exc!r}", RuntimeWarning, stacklevel=3)


def _import_object(target: str) -> Any:
    module_name, _, attr = target.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def _patch_utils(module: Any, strict: bool) -> None:
    algos: dict[str, type] = module.ALGOS
    for name, entry in ZOO_ALGOS.items():
        try:
            algo_class = _import_object(entry.algo_class)
        except Exception as exc:
            _fail(
                strict,
                f"staq_sb3: --algo {name} is unavailable in RL-Zoo, importing {entry.algo_class} failed",
                exc,
            )
            continue
        existing = algos.get(name)
        if existing is not None and existing.__qualname__ != algo_class.__qualname__:
            _fail(
                strict,
                f"staq_sb3: RL-Zoo already has --algo {name}",
                ValueError(f"{existing!r} is registered"),
            )
            continue
        algos[name] = algo_class
    try:
        from staq_sb3.envs import register_envs

        register_envs()
    except Exception as exc:
        _fail(strict, "staq_sb3: registering the staq_sb3 environments failed", exc)
    _warn_if_atari_is_missing(sys.argv)


def _warn_if_atari_is_missing(argv: list[str]) -> None:
    """RL-Zoo's train script says only "not found in gym registry" for an Atari id without ale-py: say why."""
    from staq_sb3.envs import check_atari_available

    if "--env" in argv[:-1]:
        try:
            check_atari_available(argv[argv.index("--env") + 1])
        except ModuleNotFoundError as exc:
            warnings.warn(str(exc), RuntimeWarning, stacklevel=2)


def _patch_hyperparams_opt(module: Any, strict: bool) -> None:
    for name, entry in ZOO_ALGOS.items():
        module.HYPERPARAMS_SAMPLER[name] = entry.sampler
        module.HYPERPARAMS_CONVERTER[name] = entry.converter


_WRAPPED_MARK = "__staq_sb3_default_config__"


ZOO_EVAL_NAMES: dict[str, str] = {"MinAtarCNN": "staq_sb3.torch_layers:MinAtarCNN"}
"""Names that our yml files' ``policy_kwargs`` strings may use (``hyperparams/dqn_cnn.yml``): RL-Zoo
``eval``-s those strings in ``rl_zoo3.exp_manager``'s namespace, which knows only ``nn`` and its imports."""


def _patch_exp_manager(module: Any, strict: bool) -> None:
    """Default ``config`` of our algorithms: our yml, not ``rl_zoo3/hyperparams/<algo>.yml``; the names of
    :data:`ZOO_EVAL_NAMES` in the namespace where RL-Zoo evaluates ``policy_kwargs``."""
    for name, target in ZOO_EVAL_NAMES.items():
        existing = getattr(module, name, None)
        obj = _import_object(target)
        if existing is not None and existing is not obj:
            _fail(strict, f"staq_sb3: rl_zoo3.exp_manager already has a {name}", ValueError(f"{existing!r}"))
            continue
        setattr(module, name, obj)
    manager = module.ExperimentManager
    original = manager.__init__
    if getattr(original, _WRAPPED_MARK, False):
        return
    signature = inspect.signature(original)

    @functools.wraps(original)
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        bound = signature.bind(self, *args, **kwargs)
        algo = bound.arguments.get("algo")
        if not bound.arguments.get("config") and algo in ZOO_ALGOS:
            # exactly as if --conf-file <our yml> had been given
            bound.arguments["config"] = default_hyperparams_file(algo)
        original(*bound.args, **bound.kwargs)

    setattr(__init__, _WRAPPED_MARK, True)
    manager.__init__ = __init__

    original_objective = manager.objective

    @functools.wraps(original_objective)
    def objective(self: Any, trial: optuna.Trial) -> float:
        if self.algo in ZOO_ALGOS:  # tell our samplers the budget (RL-Zoo's sampler signature has none)
            trial.set_user_attr("n_timesteps", int(self.n_timesteps))
            if "learning_starts" in self._hyperparams:
                trial.set_user_attr("learning_starts", int(self._hyperparams["learning_starts"]))
        return original_objective(self, trial)

    manager.objective = objective

    original_load_trial = manager.load_trial

    @functools.wraps(original_load_trial)
    def load_trial(
        self: Any, storage: str, study_name: str, trial_id: int | None = None, convert: bool = True
    ) -> dict[str, Any]:
        if self.algo not in ZOO_ALGOS:
            return original_load_trial(self, storage, study_name, trial_id, convert)
        params = select_trial(_load_study(storage, study_name), trial_id).params
        return ZOO_ALGOS[self.algo].converter(params) if convert else params

    manager.load_trial = load_trial


_PATCHES: dict[str, Callable[[Any, bool], None]] = {
    "rl_zoo3.utils": _patch_utils,
    "rl_zoo3.hyperparams_opt": _patch_hyperparams_opt,
    "rl_zoo3.exp_manager": _patch_exp_manager,
}


def patch_module(name: str, module: Any, strict: bool = True) -> None:
    """Add our entries to the just-imported rl_zoo3 module ``name`` (see the module docstring).

    :param strict: raise on a failing registration; ``False`` (the import hook) warns instead.
    """
    _PATCHES[name](module, strict)


def register() -> None:
    """Make ``--algo staq`` / ``--algo mdqn`` work in this process's RL-Zoo (idempotent).

    Needed only without the installed ``.pth`` hook. Imports rl_zoo3 (and so optuna, torch).
    """
    for name in _PATCHES:
        patch_module(name, importlib.import_module(name))


def _load_study(storage: str, study_name: str) -> optuna.Study:
    """The study named ``study_name`` in ``storage`` (a journal ``*.log`` file or an RDB URL), as RL-Zoo opens it."""
    import optuna

    if storage.endswith(".log"):
        backend = optuna.storages.journal.JournalFileBackend(storage)
        optuna_storage: Any = optuna.storages.JournalStorage(backend)
    else:
        optuna_storage = storage
    return optuna.load_study(storage=optuna_storage, study_name=study_name)


def select_trial(study: optuna.Study, trial_id: int | None = None) -> optuna.trial.FrozenTrial:
    """Trial ``trial_id`` of ``study`` (its number, the index into ``study.trials``), or the best one.

    :raises ValueError: ``trial_id`` is not one of the study's trials, the trial is not COMPLETE
        (failed, pruned, still running: its params did not finish a training), or no trial is
        complete; the message lists the study's trial numbers and its complete ones
    """
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    complete = [t.number for t in trials if t.state == TrialState.COMPLETE]
    valid = f"study {study.study_name!r} has trials {_ranges([t.number for t in trials]) or 'none'}"
    valid += f", complete: {_ranges(complete) or 'none'}"
    if trial_id is None:
        if not complete:
            raise ValueError(f"no best trial: {valid}")
        return study.best_trial
    numbers = {t.number: t for t in trials}
    try:
        number = None if isinstance(trial_id, bool) else operator.index(trial_id)  # ints, numpy ints
    except TypeError:
        number = None
    if number not in numbers:
        raise ValueError(f"trial_id={trial_id!r} is invalid: {valid}")
    trial = numbers[number]
    if trial.state != TrialState.COMPLETE:
        raise ValueError(f"trial_id={number} is invalid: trial {number} is {trial.state.name}, not COMPLETE; {valid}")
    return trial


def _ranges(numbers: list[int]) -> str:
    """``[0, 1, 2, 5, 7, 8]`` -> ``"0-2, 5, 7-8"``."""
    spans: list[list[int]] = []
    for n in sorted(numbers):
        if spans and n == spans[-1][1] + 1:
            spans[-1][1] = n
        else:
            spans.append([n, n])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in spans)


def load_trial_hyperparams(
    storage: str, study_name: str, algo: str = "staq", trial_id: int | None = None
) -> dict[str, Any]:
    """Constructor kwargs of a finished trial (the best one by default), as RL-Zoo's ``load_trial``.

    :param storage: what was given as ``--storage``: a journal ``*.log`` file or an RDB URL.
    :param study_name: the ``--study-name``.
    :param algo: which converter to apply (a key of :data:`ZOO_ALGOS`).
    :param trial_id: the trial's number (its index into ``study.trials``); ``None`` for the best trial.
    :raises ValueError: an unknown ``algo``, or a trial :func:`select_trial` refuses
    """
    if algo not in ZOO_ALGOS:
        raise ValueError(f"algo={algo!r} is invalid: expected one of {', '.join(ZOO_ALGOS)}")
    return ZOO_ALGOS[algo].converter(select_trial(_load_study(storage, study_name), trial_id).params)


# ------------------------------------------------------------------------------
# python -m staq_sb3.zoo <script> <rl_zoo3 args>
# ------------------------------------------------------------------------------

_SCRIPTS = {
    "train": "rl_zoo3.train:train",
    "enjoy": "rl_zoo3.enjoy:enjoy",
    "plot_train": "rl_zoo3.plots:plot_train",
    "plot_from_file": "rl_zoo3.plots:plot_from_file",
    "all_plots": "rl_zoo3.plots:all_plots",
}


def main(argv: list[str] | None = None) -> int:
    """``python -m staq_sb3.zoo SCRIPT ARGS``: :func:`register`, then RL-Zoo's SCRIPT with ARGS."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] not in _SCRIPTS:
        print(
            f"usage: python -m staq_sb3.zoo {{{','.join(_SCRIPTS)}}} [rl_zoo3 arguments]",
            file=sys.stderr,
        )
        return 2
    register()
    script, *script_args = argv
    sys.argv = [
        f"python -m staq_sb3.zoo {script}",
        *script_args,
    ]  # what argparse shows as prog
    _import_object(_SCRIPTS[script])()
    return 0


if __name__ == "__main__":
    # Run the imported staq_sb3.zoo, not this __main__ copy, so there is one ZOO_ALGOS.
    from staq_sb3.zoo import main as _main

    sys.exit(_main())
