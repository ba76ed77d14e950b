"""Tests of staq_sb3.zoo and of the start-up hook (_staq_sb3_zoo_hook, staq_sb3_zoo.pth).

The end-to-end tests run RL-Zoo's own commands in fresh processes, as a user would. With
staq_sb3 pip-installed (wheel or editable) they are literally ``python -m rl_zoo3.train ...``;
from a checkout that is not installed, the same modules are run after
``site.addsitedir(<repo>)``, which applies the repo's ``staq_sb3_zoo.pth`` exactly as ``site``
does at start-up for site-packages.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import inspect
import json
import os
import site
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PTH_NAME = "staq_sb3_zoo.pth"
PTH_INSTALLED = any((Path(d) / PTH_NAME).is_file() for d in [*site.getsitepackages(), site.getusersitepackages()])

# Tiny budgets: a few hundred steps, two policy updates (StaQ), a small network.
TINY = {
    "staq": [
        "learning_starts:100",
        "policy_update_interval:200",
        "memory_size:4",
        "buffer_size:2000",
        "batch_size:32",
        "policy_kwargs:dict(net_arch=[32, 32])",
    ],
    "mdqn": [
        "learning_starts:100",
        "buffer_size:2000",
        "batch_size:32",
        "policy_kwargs:dict(net_arch=[32, 32])",
    ],
}
ALGOS = tuple(TINY)
N_STEPS = "400"
OPTIMIZE = [
    "-optimize",
    "--n-trials",
    "2",
    "--n-jobs",
    "1",
    "--sampler",
    "tpe",
    "--pruner",
    "median",
    "--n-startup-trials",
    "1",
    "--n-evaluations",
    "2",
    "--no-optim-plots",
]

_BOOT = (
    "import runpy, site, sys; site.addsitedir({repo!r}); "
    "runpy.run_module(sys.argv.pop(1), run_name='__main__', alter_sys=True)"
)


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "STAQ_SB3_NO_ZOO_HOOK"}
    env.update(
        OMP_NUM_THREADS="1",
        MKL_NUM_THREADS="1",
        PYTHONWARNINGS="ignore::DeprecationWarning",
        **extra,
    )
    return env


def module_command(module: str, *args: str) -> list[str]:
    """``python -m module args`` as the installed .pth sees it (see the module docstring)."""
    if PTH_INSTALLED:
        return [sys.executable, "-m", module, *args]
    return [sys.executable, "-c", _BOOT.format(repo=str(REPO)), module, *args]


def rl_zoo3_script(*args: str) -> list[str]:
    """RL-Zoo's console script ``rl_zoo3 args``."""
    script = Path(sys.executable).parent / "rl_zoo3"
    if PTH_INSTALLED and script.is_file():
        return [str(script), *args]
    return module_command("rl_zoo3.cli", *args)


def run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run ``cmd`` in ``cwd``; fail with its output unless it exits 0."""
    proc = subprocess.run(
        cmd,
        check=False,
        cwd=cwd,
        env=env or _env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    tail = f"--- stdout\n{proc.stdout[-4000:]}\n--- stderr\n{proc.stderr[-4000:]}"
    assert proc.returncode == 0, f"{cmd}\n{tail}"
    return proc


def python_code(code: str, cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter whose start-up applied the .pth (installed or the repo's)."""
    prelude = "" if PTH_INSTALLED else f"import site; site.addsitedir({str(REPO)!r})\n"
    return run([sys.executable, "-c", prelude + code], cwd, env)


def train_args(algo: str, env_id: str = "CartPole-v1", *extra: str) -> list[str]:
    """A tiny training run; ``extra`` goes before ``--hyperparams`` (which takes the rest)."""
    args = f"--algo {algo} --env {env_id} -n {N_STEPS} --eval-freq 200 --eval-episodes 2".split()
    return [*args, "-f", "logs", "--seed", "1", *extra, "--hyperparams", *TINY[algo]]


def saved_config(run_dir: Path, env_id: str = "CartPole-v1") -> dict:
    import yaml

    return dict(yaml.load((run_dir / env_id / "config.yml").read_text(), Loader=yaml.UnsafeLoader))


def algo_class(algo: str) -> type:
    from staq_sb3.zoo import ZOO_ALGOS, _import_object

    return _import_object(ZOO_ALGOS[algo].algo_class)


# ------------------------------------------------------------------------------
# Start-up cost and import hygiene
# ------------------------------------------------------------------------------


def test_startup_hook_loads_nothing_heavy_and_package_import_loads_no_rl_zoo3_nor_optuna(
    tmp_path: Path,
) -> None:
    code = (
        "import json, sys\n"
        "at_start = sorted(sys.modules)\n"
        "finders = [type(f).__name__ for f in sys.meta_path]\n"
        "import _staq_sb3_zoo_hook, staq_sb3, staq_sb3.zoo\n"
        "print(json.dumps({'at_start': at_start, 'finders': finders, 'watched': _staq_sb3_zoo_hook.WATCHED,\n"
        "                  'patches': list(staq_sb3.zoo._PATCHES), 'after_import': sorted(sys.modules)}))\n"
    )
    out = json.loads(python_code(code, tmp_path).stdout.strip().splitlines()[-1])
    assert "StaqZooFinder" in out["finders"]
    # (importlib.util is not listed: setuptools' editable finder imports it at start-up)
    heavy = {"staq_sb3", "torch", "numpy", "gymnasium", "rl_zoo3", "optuna"}
    assert heavy.isdisjoint(out["at_start"]), heavy & set(out["at_start"])
    assert "_staq_sb3_zoo_hook" in out["at_start"]
    assert {"rl_zoo3", "optuna"}.isdisjoint(out["after_import"])
    assert out["watched"] == out["patches"]


def test_pth_and_hook_module_are_installed_with_the_distribution() -> None:
    site_dirs = [*site.getsitepackages(), site.getusersitepackages()]
    dists = list(importlib.metadata.distributions(name="staq_sb3", path=site_dirs))
    if not dists:
        pytest.skip("staq_sb3 is not pip-installed in this interpreter")
    names = {str(f) for f in dists[0].files or []}
    assert PTH_NAME in names, "pip install did not put staq_sb3_zoo.pth into site-packages"
    editable = any(name.startswith("__editable__") for name in names)
    assert editable or "_staq_sb3_zoo_hook.py" in names
    assert PTH_INSTALLED
    pth = dists[0].locate_file(PTH_NAME)
    assert Path(pth).read_text().strip() == "import _staq_sb3_zoo_hook"


def test_importing_rl_zoo3_registers_algos_samplers_and_default_config_without_touching_loaders(
    tmp_path: Path,
) -> None:
    code = (
        "import importlib.machinery, inspect, json, sys, warnings\n"
        "import staq_sb3.zoo as zoo\n"
        "zoo.ZOO_ALGOS['broken'] = zoo.ZooAlgo('no_such_module:X', zoo.sample_staq_params, zoo.convert_staq_params, 'x.yml')\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    warnings.simplefilter('always')\n"
        "    import rl_zoo3.train\n"
        "from rl_zoo3 import ALGOS\n"
        "from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER\n"
        "from rl_zoo3.exp_manager import ExperimentManager\n"
        "mods = [sys.modules[m] for m in ('rl_zoo3.utils', 'rl_zoo3.hyperparams_opt', 'rl_zoo3.exp_manager')]\n"
        "print(json.dumps({\n"
        "    'algos': {k: v.__module__ + '.' + v.__qualname__ for k, v in ALGOS.items()},\n"
        "    'samplers': sorted(HYPERPARAMS_SAMPLER), 'converters': sorted(HYPERPARAMS_CONVERTER),\n"
        "    'wrapped': hasattr(ExperimentManager.__init__, '__wrapped__'),\n"
        "    'loaders': [type(m.__loader__).__name__ for m in mods] + [type(m.__spec__.loader).__name__ for m in mods],\n"
        "    'source_ok': all(inspect.getsource(m) for m in mods),\n"
        "    'warnings': [str(w.message) for w in caught if 'staq_sb3' in str(w.message)],\n"
        "}))\n"
    )
    out = json.loads(python_code(code, tmp_path).stdout.strip().splitlines()[-1])
    assert out["algos"]["staq"] == "staq_sb3.staq.StaQ"
    assert out["algos"]["mdqn"] == "staq_sb3.mdqn.MDQN"
    assert "ppo" in out["algos"] and "broken" not in out["algos"]
    assert {"staq", "mdqn"} <= set(out["samplers"]) and {"staq", "mdqn"} <= set(out["converters"])
    assert out["wrapped"]
    assert set(out["loaders"]) == {"SourceFileLoader"}
    assert out["source_ok"]
    assert any("--algo broken" in w and "no_such_module" in w for w in out["warnings"]), out["warnings"]


# ------------------------------------------------------------------------------
# register(), the default config, argparse (in this process)
# ------------------------------------------------------------------------------


def test_register_is_idempotent() -> None:
    from staq_sb3 import zoo

    zoo.register()
    from rl_zoo3 import hyperparams_opt
    from rl_zoo3.exp_manager import ExperimentManager
    from rl_zoo3.utils import ALGOS

    before = (
        dict(ALGOS),
        dict(hyperparams_opt.HYPERPARAMS_SAMPLER),
        ExperimentManager.__init__,
    )
    zoo.register()
    zoo.register()
    assert (
        dict(ALGOS),
        dict(hyperparams_opt.HYPERPARAMS_SAMPLER),
        ExperimentManager.__init__,
    ) == before
    assert ALGOS["staq"] is algo_class("staq") and ALGOS["mdqn"] is algo_class("mdqn")
    assert hyperparams_opt.HYPERPARAMS_CONVERTER["staq"] is zoo.convert_staq_params
    assert not hasattr(inspect.unwrap(ExperimentManager.__init__), "__wrapped__")
    assert ExperimentManager.__init__.__wrapped__ is inspect.unwrap(ExperimentManager.__init__)  # wrapped once


def test_default_config_is_the_packaged_yml_unless_conf_file_is_given(
    tmp_path: Path,
) -> None:
    from staq_sb3 import zoo

    zoo.register()
    from rl_zoo3.exp_manager import ExperimentManager

    args = argparse.Namespace()
    for algo in ALGOS:
        config = ExperimentManager(args, algo, "CartPole-v1", str(tmp_path)).config
        assert config == zoo.default_hyperparams_file(algo)
        assert Path(config).is_file() and Path(config).name == f"{algo}.yml"
    assert ExperimentManager(args, "staq", "CartPole-v1", str(tmp_path), config="mine.yml").config == "mine.yml"
    ppo_config = Path(ExperimentManager(args, "ppo", "CartPole-v1", str(tmp_path)).config)
    assert ppo_config.parts[-3:] == ("rl_zoo3", "hyperparams", "ppo.yml")


def test_unknown_algo_is_still_rejected_by_rl_zoo3_argparse(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    from staq_sb3 import zoo

    zoo.register()
    from rl_zoo3.train import train

    monkeypatch.setattr(sys, "argv", ["train", "--algo", "not_an_algo", "--env", "CartPole-v1"])
    with pytest.raises(SystemExit) as excinfo:
        train()
    assert excinfo.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'not_an_algo'" in err and "'staq'" in err and "'mdqn'" in err


def test_zoo_main_without_a_known_script_prints_usage(capsys) -> None:
    from staq_sb3.zoo import main

    assert main([]) == 2
    assert main(["fly"]) == 2
    assert "usage: python -m staq_sb3.zoo {train,enjoy" in capsys.readouterr().err


# ------------------------------------------------------------------------------
# Samplers and converters (in this process)
# ------------------------------------------------------------------------------


@pytest.mark.parametrize("algo", ALGOS)
def test_sampled_params_are_constructor_kwargs_and_converting_trial_params_gives_them_back(
    algo: str,
) -> None:
    import optuna

    from staq_sb3.zoo import ZOO_ALGOS

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    accepted = set(inspect.signature(algo_class(algo).__init__).parameters)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    additional_args = {"using_her_replay_buffer": False, "her_kwargs": {}}
    for _ in range(20):
        trial = study.ask()
        sampled = ZOO_ALGOS[algo].sampler(trial, 0, 1, additional_args)
        assert set(sampled) <= accepted, set(sampled) - accepted
        assert ZOO_ALGOS[algo].converter(trial.params) == sampled
        if algo == "staq":
            assert 0 < sampled["ent_weight_final"] <= sampled["ent_weight_initial"]
            assert sampled["memory_size"] >= 1
        study.tell(trial, 0.0)


def _intervals(budget: dict[str, int], n: int = 40) -> list[int]:
    """``policy_update_interval`` of ``n`` random trials whose user attributes hold ``budget``."""
    import optuna

    from staq_sb3.zoo import sample_staq_params

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    intervals = []
    for _ in range(n):
        trial = study.ask()
        for key, value in budget.items():
            trial.set_user_attr(key, value)
        intervals.append(sample_staq_params(trial, 0, 1, {})["policy_update_interval"])
        study.tell(trial, 0.0)
    return intervals


def test_the_staq_sampler_clamps_policy_update_interval_so_every_trial_updates_its_policy() -> None:
    # -n 5000, learning_starts 1000: the first update needs interval <= 4000 (paper range [1000, 10000])
    with pytest.warns(UserWarning, match=r"policy_update_interval is sampled in \[1000, 4000\]"):
        clamped = _intervals({"n_timesteps": 5000, "learning_starts": 1000})
    assert all(1000 <= i <= 4000 for i in clamped)
    with pytest.warns(UserWarning, match=r"\[500, 500\]"):  # below the paper's range: its lower end moves too
        assert _intervals({"n_timesteps": 1500, "learning_starts": 1000}, n=3) == [500, 500, 500]
    full = _intervals({"n_timesteps": 50_000, "learning_starts": 1000})  # room for the paper's range
    assert all(1000 <= i <= 10_000 for i in full) and max(full) > 4000
    assert max(_intervals({})) > 4000  # no budget known (a hand-written Optuna loop): the paper's range
    for budget in ({"n_timesteps": 1000, "learning_starts": 1000}, {"n_timesteps": 100}):  # default 1000
        # a smoke run (RL-Zoo's own tests: -n 100): sampled as usual, with a loud warning (issue 22)
        with pytest.warns(UserWarning, match=r"NO TRIAL WILL UPDATE ITS POLICY: .*learning_starts=1000"):
            assert all(1000 <= i <= 10_000 for i in _intervals(budget, n=2))


def test_rl_zoo_objective_tells_the_staq_sampler_its_budget(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import optuna

    from staq_sb3 import zoo

    zoo.register()
    from rl_zoo3 import exp_manager

    class Sampled(Exception):
        pass

    def stop(**kwargs):  # the objective builds the model right after sampling: stop there
        raise Sampled(kwargs)

    monkeypatch.setitem(exp_manager.ALGOS, "staq", stop)
    manager = exp_manager.ExperimentManager(
        argparse.Namespace(), "staq", "CartPole-v1", str(tmp_path), n_timesteps=3000
    )
    manager._hyperparams = {"learning_starts": 1000}  # what setup_experiment leaves from the yml
    trial = optuna.create_study().ask()
    with pytest.warns(UserWarning, match=r"sampled in \[1000, 2000\]"), pytest.raises(Sampled) as sampled:
        manager.objective(trial)
    assert trial.user_attrs["n_timesteps"] == 3000 and trial.user_attrs["learning_starts"] == 1000
    assert 1000 <= sampled.value.args[0]["policy_update_interval"] <= 2000


@pytest.fixture
def study_with_every_state(tmp_path: Path) -> tuple[str, dict]:
    """A sqlite study ``s`` whose trials 0-4 are COMPLETE, FAIL, PRUNED, RUNNING, COMPLETE; and trial 4's kwargs."""
    import optuna

    from staq_sb3.zoo import sample_staq_params

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    study = optuna.create_study(storage=storage, study_name="s", direction="maximize")
    states = [
        optuna.trial.TrialState.COMPLETE,
        optuna.trial.TrialState.FAIL,
        optuna.trial.TrialState.PRUNED,
        None,  # still running
        optuna.trial.TrialState.COMPLETE,
    ]
    kwargs = {}
    for number, state in enumerate(states):
        trial = study.ask()
        kwargs[number] = sample_staq_params(trial, 0, 1, {})
        if state is not None:
            study.tell(trial, float(number) if state == optuna.trial.TrialState.COMPLETE else None, state=state)
    return storage, kwargs


def test_load_trial_hyperparams_refuses_a_trial_that_is_not_complete_and_an_unknown_id(
    study_with_every_state: tuple[str, dict],
) -> None:
    from staq_sb3.zoo import load_trial_hyperparams

    storage, kwargs = study_with_every_state
    assert load_trial_hyperparams(storage, "s", "staq", trial_id=0) == kwargs[0]
    assert load_trial_hyperparams(storage, "s", "staq") == kwargs[4]  # the best
    valid = "study 's' has trials 0-4, complete: 0, 4"
    for number, state in ((1, "FAIL"), (2, "PRUNED"), (3, "RUNNING")):
        with pytest.raises(
            ValueError, match=rf"trial_id={number} is invalid: trial {number} is {state}, not COMPLETE; {valid}"
        ):
            load_trial_hyperparams(storage, "s", "staq", trial_id=number)
    for bad in (5, -1, True, "1", 1.0):
        with pytest.raises(ValueError, match=rf"trial_id={bad!r} is invalid: {valid}"):
            load_trial_hyperparams(storage, "s", "staq", trial_id=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="algo='dqn' is invalid"):
        load_trial_hyperparams(storage, "s", "dqn")


def test_rl_zoo_trial_id_goes_through_the_same_check(study_with_every_state: tuple[str, dict], tmp_path: Path) -> None:
    from staq_sb3 import zoo

    zoo.register()
    from rl_zoo3.exp_manager import ExperimentManager

    storage, kwargs = study_with_every_state
    manager = ExperimentManager(argparse.Namespace(), "staq", "CartPole-v1", str(tmp_path))
    assert manager.load_trial(storage, "s", 4) == kwargs[4]
    with pytest.raises(ValueError, match="trial 1 is FAIL, not COMPLETE"):
        manager.load_trial(storage, "s", 1)


# ------------------------------------------------------------------------------
# RL-Zoo's commands, end to end (fresh processes)
# ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One tiny ``python -m rl_zoo3.train`` run per algorithm: {algo: working directory}."""
    runs = {}
    for algo in ALGOS:
        cwd = tmp_path_factory.mktemp(f"train_{algo}")
        run(module_command("rl_zoo3.train", *train_args(algo)), cwd)
        runs[algo] = cwd
    return runs


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.xdist_group("zoo-trained")  # one xdist worker trains once for all four
def test_python_m_rl_zoo3_train_saves_the_model(trained: dict[str, Path], algo: str) -> None:
    run_dir = trained[algo] / "logs" / algo / "CartPole-v1_1"
    assert (run_dir / "CartPole-v1.zip").is_file()
    assert (run_dir / "evaluations.npz").is_file()
    config = saved_config(run_dir)
    assert ("kl_weight" if algo == "staq" else "temperature") in config  # from the packaged yml


@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.xdist_group("zoo-trained")
def test_python_m_rl_zoo3_enjoy_runs_the_trained_model(trained: dict[str, Path], algo: str) -> None:
    args = [
        "--algo",
        algo,
        "--env",
        "CartPole-v1",
        "--folder",
        "logs",
        "-n",
        "50",
        "--no-render",
    ]
    run(module_command("rl_zoo3.enjoy", *args), trained[algo])


@pytest.mark.parametrize("algo", ALGOS)
def test_rl_zoo3_console_script_trains_on_acrobot(tmp_path: Path, algo: str) -> None:
    run(rl_zoo3_script("train", *train_args(algo, "Acrobot-v1")), tmp_path)
    assert (tmp_path / "logs" / algo / "Acrobot-v1_1" / "Acrobot-v1.zip").is_file()


@pytest.mark.parametrize("algo", ALGOS)
def test_optuna_study_in_a_journal_file_then_best_trial_builds_a_valid_model(tmp_path: Path, algo: str) -> None:
    journal = "logs/study.log"
    args = train_args(
        algo,
        "CartPole-v1",
        *OPTIMIZE,
        "--storage",
        journal,
        "--study-name",
        f"{algo}-cartpole",
    )
    run(module_command("rl_zoo3.train", *args), tmp_path)
    assert (tmp_path / journal).is_file()
    assert list((tmp_path / "logs" / algo).glob("report_CartPole-v1_2-trials-*.csv"))

    from staq_sb3.zoo import load_trial_hyperparams, register

    kwargs = load_trial_hyperparams(str(tmp_path / journal), f"{algo}-cartpole", algo)
    algo_class(algo)("MlpPolicy", "CartPole-v1", **kwargs)  # the constructor validates them

    register()  # RL-Zoo's own path: ExperimentManager.load_trial -> HYPERPARAMS_CONVERTER
    from rl_zoo3.exp_manager import ExperimentManager

    manager = ExperimentManager(argparse.Namespace(), algo, "CartPole-v1", str(tmp_path / "unused"))
    assert manager.load_trial(str(tmp_path / journal), f"{algo}-cartpole") == kwargs


def test_optuna_study_in_sqlite_then_training_reuses_a_trial(tmp_path: Path) -> None:
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    no_pruner = [arg if arg != "median" else "none" for arg in OPTIMIZE]  # trial 1 completes: it can be reused
    args = train_args(
        "staq",
        "CartPole-v1",
        *no_pruner,
        "--storage",
        storage,
        "--study-name",
        "staq-sql",
    )
    run(module_command("rl_zoo3.train", *args), tmp_path)

    from staq_sb3.zoo import load_trial_hyperparams

    kwargs = load_trial_hyperparams(storage, "staq-sql", "staq", trial_id=1)
    algo_class("staq")("MlpPolicy", "CartPole-v1", **kwargs)

    # --trial-id 1: RL-Zoo trains with trial 1's converted params (0 would be ignored by RL-Zoo)
    reuse = [
        "-f",
        "reuse",
        "--storage",
        storage,
        "--study-name",
        "staq-sql",
        "--trial-id",
        "1",
    ]
    run(
        module_command("rl_zoo3.train", *train_args("staq", "CartPole-v1", *reuse)),
        tmp_path,
    )
    config = saved_config(tmp_path / "reuse" / "staq" / "CartPole-v1_1")
    assert config["kl_weight"] == kwargs["kl_weight"]  # not in TINY, so it is the trial's


def test_python_m_staq_sb3_zoo_train_works_without_the_startup_hook(
    tmp_path: Path,
) -> None:
    env = _env(STAQ_SB3_NO_ZOO_HOOK="1")
    if not PTH_INSTALLED:
        env["PYTHONPATH"] = os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")])
    run(
        [sys.executable, "-m", "staq_sb3.zoo", "train", *train_args("staq")],
        tmp_path,
        env,
    )
    assert (tmp_path / "logs" / "staq" / "CartPole-v1_1" / "CartPole-v1.zip").is_file()


def test_dqn_cnn_yml_trains_sb3_dqn_with_the_minatar_cnn_through_rl_zoo3_train(tmp_path: Path) -> None:
    """``hyperparams/dqn_cnn.yml`` names ``MinAtarCNN`` in ``policy_kwargs``; RL-Zoo evaluates that string in
    its own namespace, where the startup hook put the name (``staq_sb3.zoo.ZOO_EVAL_NAMES``)."""
    args = ["--algo", "dqn", "--env", "MinAtar/Breakout-v1", "-n", "300", "--eval-freq", "-1", "-f", "logs"]
    args += ["--conf-file", str(REPO / "hyperparams" / "dqn_cnn.yml")]
    args += ["--hyperparams", "learning_starts:100", "buffer_size:1000", "train_freq:4"]
    run(module_command("rl_zoo3.train", *args), tmp_path)
    code = (
        "from stable_baselines3 import DQN\n"
        "from staq_sb3.torch_layers import MinAtarCNN\n"
        "model = DQN.load('logs/dqn/MinAtar-Breakout-v1_1/MinAtar-Breakout-v1.zip', device='cpu')\n"
        "assert isinstance(model.q_net.features_extractor, MinAtarCNN), type(model.q_net.features_extractor)\n"
        "assert len(model.q_net.q_net) == 1  # net_arch=[]: the head is one linear layer\n"
    )
    python_code(code, tmp_path)


def test_register_refuses_to_shadow_another_object_in_rl_zoo_namespace(monkeypatch: pytest.MonkeyPatch) -> None:
    import rl_zoo3.exp_manager

    from staq_sb3 import zoo

    monkeypatch.setattr(rl_zoo3.exp_manager, "MinAtarCNN", object(), raising=False)
    with pytest.raises(RuntimeError, match="already has a MinAtarCNN"):
        zoo.patch_module("rl_zoo3.exp_manager", rl_zoo3.exp_manager)
