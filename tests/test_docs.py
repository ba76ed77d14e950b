"""The documentation builds and says what the code does.

- ``docs/`` builds with Sphinx, warnings as errors (skipped, with the reason, where Sphinx is not installed:
  ``pip install -e ".[docs]"``), and its API reference holds every public name of the package.
- Every Python code block of ``docs/**/*.rst``, ``README.md`` runs, in a
  fresh namespace and a temporary folder, with ``learn()`` capped at ``STAQ_SB3_DOCS_MAX_STEPS`` environment
  steps (default 300; a budget cap only: the examples' own arguments are untouched) and ``evaluate_policy`` at
  2 episodes.
- Every shell command of those files is classified: RL-Zoo, benchmark and example commands have their
  arguments parsed by the program's own ``argparse`` (which then stops it), plus the checks the program would
  make next (the env id is registered, the ``--conf-file`` exists); the GPU check runs with ``--dry-run``;
  set-up commands (``pip``, ``venv``, ``ray start``) are listed, not run. A command of no known kind fails.
  The RL-Zoo commands also run end to end with the capped budget (``--runslow``).
- Every cell of the "Can I use?" tables is tried; the logger keys that the pages list are the keys the
  algorithms record; the StaQ page's Hyperparameters table lists every argument StaQ adds to SB3's, with its
  default.
- ``README.md`` keeps the two commands (the test one is what ``.ci/run`` runs), and its links resolve.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import posixpath
import re
import runpy
import shlex
import subprocess
import sys
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import staq_sb3
import staq_sb3.envs
import staq_sb3.zoo
from staq_sb3 import MDQN, StaQ
from staq_sb3.validation import UnsupportedSpaceError

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
MAX_STEPS = int(os.environ.get("STAQ_SB3_DOCS_MAX_STEPS", "300"))
SPHINX_ARGS = ["-W", "--keep-going", "-b", "html", "docs", "docs/_build/html"]
"""The documented build command (docs/guide/install.rst), as arguments of ``python -m sphinx``."""
HAS_SPHINX = importlib.util.find_spec("sphinx") is not None


# ---------------------------------------------------------------------------------------------------- code blocks
@dataclass(frozen=True)
class Block:
    path: Path
    line: int  # first line of the code, 1-based
    language: str
    code: str

    @property
    def id(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def _rst_blocks(path: Path) -> list[Block]:
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks = []
    for i, line in enumerate(lines):
        match = re.match(r"^(\s*)\.\. code-block:: (\w+)\s*$", line)
        if not match:
            continue
        indent, body, j = len(match.group(1)), [], i + 1
        while j < len(lines) and (lines[j].strip() == "" or lines[j].lstrip().startswith(":")):
            j += 1  # blank lines and options
        start = j
        while j < len(lines) and (lines[j].strip() == "" or len(lines[j]) - len(lines[j].lstrip()) > indent):
            body.append(lines[j])
            j += 1
        text = "\n".join(body)
        code_indent = min(len(b) - len(b.lstrip()) for b in body if b.strip())
        code = "\n".join(b[code_indent:] for b in body).strip("\n")
        blocks.append(Block(path, start + 1, match.group(2), code + "\n" if text else ""))
    return blocks


def _markdown_blocks(path: Path) -> list[Block]:
    lines = path.read_text(encoding="utf-8").splitlines()
    blocks, i = [], 0
    while i < len(lines):
        match = re.match(r"^```(\w*)\s*$", lines[i])
        if match:
            j = i + 1
            while not lines[j].startswith("```"):
                j += 1
            blocks.append(Block(path, i + 2, match.group(1) or "text", "\n".join(lines[i + 1 : j]) + "\n"))
            i = j
        i += 1
    return blocks


DOC_FILES = [
    *sorted(DOCS.rglob("*.rst")),
    ROOT / "README.md",
]
BLOCKS = [block for path in DOC_FILES for block in (_rst_blocks if path.suffix == ".rst" else _markdown_blocks)(path)]
PYTHON_BLOCKS = [block for block in BLOCKS if block.language == "python"]
SHELL_BLOCKS = [block for block in BLOCKS if block.language in ("bash", "sh", "shell", "console")]


def test_the_pages_have_code_blocks_of_known_languages_only() -> None:
    assert len(PYTHON_BLOCKS) >= 10 and len(SHELL_BLOCKS) >= 10, "the block extraction found too little"
    unknown = {block.id: block.language for block in BLOCKS if block.language not in ("python", "bash", "text")}
    assert not unknown, f"code blocks of a language this test does not check: {unknown}"


@contextlib.contextmanager
def capped_budgets(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """``learn()`` stops after ``MAX_STEPS`` steps and ``evaluate_policy`` after 2 episodes (tiny budgets)."""
    import stable_baselines3.common.evaluation as evaluation

    setup_learn = BaseAlgorithm._setup_learn
    evaluate_policy = evaluation.evaluate_policy

    def capped_setup_learn(self: BaseAlgorithm, total_timesteps: int, *args: Any, **kwargs: Any) -> Any:
        return setup_learn(self, min(int(total_timesteps), MAX_STEPS), *args, **kwargs)

    def capped_evaluate_policy(*args: Any, n_eval_episodes: int = 10, **kwargs: Any) -> Any:
        return evaluate_policy(*args, n_eval_episodes=min(n_eval_episodes, 2), **kwargs)

    monkeypatch.setattr(BaseAlgorithm, "_setup_learn", capped_setup_learn)
    monkeypatch.setattr(evaluation, "evaluate_policy", capped_evaluate_policy)
    yield


@pytest.mark.parametrize("block", PYTHON_BLOCKS, ids=[block.id for block in PYTHON_BLOCKS])
def test_python_block_runs(block: Block, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    with capped_budgets(monkeypatch), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the examples' own warnings (Gymnasium's v4 notices, ...) are not failures
        exec(compile(block.code, block.id, "exec"), {"__name__": "__main__"})


# --------------------------------------------------------------------------------------------------- shell blocks
def shell_commands(block: Block) -> list[list[str]]:
    """The simple commands of a shell block: continuation lines joined, comments dropped, split at ``&&``."""
    text = re.sub(r"\\\n", " ", block.code)
    commands = []
    for line in text.splitlines():
        words = shlex.split(line, comments=True)
        while words:
            end = words.index("&&") if "&&" in words else len(words)
            commands.append(words[:end])
            words = words[end + 1 :]
    return commands


SETUP_COMMANDS = {
    ("python3", "-m", "venv"): "creates a virtual environment (.ci/run does)",
    (".venv/bin/pip", "install"): "installs packages (.ci/run does)",
    ("pip", "install"): "installs packages",
    ("ray", "start"): "starts a Ray cluster node",
    ("ray", "stop"): "stops a Ray cluster node",
}
"""Commands that are not run, with the reason."""


class _Parsed(Exception):
    def __init__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace) -> None:
        super().__init__(parser.prog)
        self.parser, self.namespace = parser, namespace


@contextlib.contextmanager
def stop_after_parsing(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Any ``ArgumentParser.parse_args`` parses (a bad argument exits with argparse's message), then stops."""
    parse_args = argparse.ArgumentParser.parse_args

    def parse_then_stop(self: argparse.ArgumentParser, args: Any = None, namespace: Any = None) -> Any:
        raise _Parsed(self, parse_args(self, args, namespace))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    yield


def _module_and_args(words: list[str]) -> tuple[str, str, list[str]] | None:
    """``("module" | "path" | "console", target, args)`` of a Python command, or None."""
    python = words[0] in ("python", "python3", ".venv/bin/python")
    if python and len(words) >= 3 and words[1] == "-m":
        return "module", words[2], words[3:]
    if python and len(words) >= 2 and words[1].endswith(".py"):
        return "path", words[1], words[2:]
    if words[0] == "rl_zoo3":
        return "console", "rl_zoo3.cli", words[1:]
    return None


def _run_python(kind: str, target: str, args: list[str]) -> None:
    program = {"module": target, "path": target, "console": "rl_zoo3"}[kind]
    sys.argv = [program, *args]
    warnings.filterwarnings("ignore", message=".*found in sys.modules after import of package", category=RuntimeWarning)
    try:
        if kind == "path":
            runpy.run_path(str(ROOT / target), run_name="__main__")
        elif kind == "console":
            from rl_zoo3.cli import main

            main()
        else:
            runpy.run_module(target, run_name="__main__", alter_sys=True)
    except SystemExit as exit_:  # a program that ends with sys.exit(main())
        assert exit_.code in (0, None), f"{shlex.join(sys.argv)} exited with {exit_.code}"


def _after_parsing(namespace: argparse.Namespace) -> None:
    """What the zoo checks next: a known env id (Atari needs ale-py) and an existing ``--conf-file``."""
    env = getattr(namespace, "env", None)
    if isinstance(env, str) and not (staq_sb3.envs.is_atari_id(env) and importlib.util.find_spec("ale_py") is None):
        if staq_sb3.envs.is_atari_id(env):
            import ale_py  # noqa: F401  (registers the ALE ids)
        assert env in gym.registry, f"--env {env} is not a registered environment id"
    for env in getattr(namespace, "envs", None) or []:
        assert env in gym.registry, f"--envs {env} is not a registered environment id"
    conf_file = getattr(namespace, "conf_file", None)
    if conf_file:
        assert (ROOT / conf_file).is_file(), f"--conf-file {conf_file} does not exist"


SHELL_COMMANDS = [(block, words) for block in SHELL_BLOCKS for words in shell_commands(block)]


@pytest.mark.parametrize(
    ("block", "words"), SHELL_COMMANDS, ids=[f"{block.id}:{' '.join(words[:3])}" for block, words in SHELL_COMMANDS]
)
def test_shell_command_parses(block: Block, words: list[str], monkeypatch: pytest.MonkeyPatch) -> None:
    command = shlex.join(words)
    for prefix, reason in SETUP_COMMANDS.items():
        if tuple(words[: len(prefix)]) == prefix:
            pytest.skip(f"not run: {reason}")
    if words[1:3] == ["-m", "pytest"]:
        pytest.skip("the test suite itself (.ci/run runs it)")
    if words[1:3] == ["-m", "sphinx"]:
        assert words[3:] == SPHINX_ARGS, f"{command}: not the build that test_docs_build runs"
        return
    if words[0] == "bash" and words[1] == "benchmark/gpu_check.sh":
        result = subprocess.run(["bash", *words[1:], "--dry-run"], cwd=ROOT, capture_output=True, text=True)
        assert result.returncode == 0, result.stdout + result.stderr
        return
    python = _module_and_args(words)
    assert python is not None, f"{block.id}: a command of no known kind: {command}"
    staq_sb3.zoo.register()  # as the installed start-up hook does (tests/test_zoo.py checks the hook)
    monkeypatch.chdir(ROOT)
    monkeypatch.setattr(sys, "argv", list(sys.argv))
    with stop_after_parsing(monkeypatch), pytest.raises(_Parsed) as parsed:
        _run_python(*python)
    _after_parsing(parsed.value.namespace)


ZOO_RUNS = [
    (block, words)
    for block, words in SHELL_COMMANDS
    if (run := _module_and_args(words)) is not None
    and (run[1] in ("rl_zoo3.train", "rl_zoo3.enjoy", "rl_zoo3.cli", "staq_sb3.zoo"))
    and not any(word.startswith("postgresql://") for word in words)  # needs a database server
    and not any(staq_sb3.envs.is_atari_id(word) for word in words)  # needs ale-py and minutes per step
]


@pytest.mark.slow
def test_rl_zoo_commands_of_each_page_run_with_a_capped_budget(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """In page order and in one folder per page (enjoy reads what train wrote; a trial id reads the study)."""
    staq_sb3.zoo.register()
    monkeypatch.setattr(sys, "argv", list(sys.argv))
    (tmp_path / "hyperparams").symlink_to(ROOT / "hyperparams")
    ran = 0
    with capped_budgets(monkeypatch), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for block, words in ZOO_RUNS:
            folder = tmp_path / block.path.relative_to(ROOT).as_posix().replace("/", "_")
            folder.mkdir(exist_ok=True)
            if not (folder / "hyperparams").exists():
                (folder / "hyperparams").symlink_to(ROOT / "hyperparams")
            monkeypatch.chdir(folder)
            run = _module_and_args(words)
            assert run is not None
            _run_python(*run)
            ran += 1
    assert ran >= 5


# ----------------------------------------------------------------------------------------------------- the build
@pytest.fixture(scope="module")
def built_docs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not HAS_SPHINX:
        pytest.skip('Sphinx is not installed: pip install -e ".[docs]"')
    out = tmp_path_factory.mktemp("docs") / "html"
    args = [*SPHINX_ARGS[:-1], str(out)]
    result = subprocess.run([sys.executable, "-m", "sphinx", *args], cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 0, f"sphinx-build {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}"
    return out


@pytest.mark.xdist_group("built-docs")  # one xdist worker builds the docs once for both
def test_docs_build(built_docs: Path) -> None:
    for page in ("index", "modules/staq", "modules/mdqn", "guide/rl_zoo", "guide/benchmark", "guide/performance"):
        assert (built_docs / f"{page}.html").is_file(), page
    for page in ("guide/theory", "api", "misc/changelog", "guide/install", "guide/quickstart"):
        assert (built_docs / f"{page}.html").is_file(), page
    staq_page = (built_docs / "modules" / "staq.html").read_text(encoding="utf-8")
    assert 'id="staq_sb3.StaQ"' in staq_page and "memory_size" in staq_page  # the parameters, from autodoc


def _inventory(built_docs: Path) -> set[str]:
    from sphinx.util.inventory import InventoryFile

    with open(built_docs / "objects.inv", "rb") as handle:
        inventory = InventoryFile.load(handle, "", posixpath.join)
    return {name for kind, items in inventory.items() if kind.startswith("py:") for name in items}


def _public_modules() -> list[str]:
    import pkgutil

    names = ["staq_sb3"]
    for info in pkgutil.walk_packages(staq_sb3.__path__, "staq_sb3."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return names


@pytest.mark.xdist_group("built-docs")
def test_the_api_reference_documents_every_public_name(built_docs: Path) -> None:
    import importlib
    import inspect

    documented = _inventory(built_docs)
    missing = []
    for module_name in _public_modules():  # staq_sb3 first: its __all__
        module = importlib.import_module(module_name)
        if module_name not in documented:
            missing.append(module_name)
        public = getattr(module, "__all__", None)
        if public is None:
            public = [
                name
                for name, obj in vars(module).items()
                if not name.startswith("_")
                and (inspect.isclass(obj) or inspect.isfunction(obj))
                and obj.__module__ == module_name
            ]
        for name in public:
            obj = getattr(module, name)
            exported = name in staq_sb3.__all__ and getattr(staq_sb3, name) is obj
            real = f"{getattr(obj, '__module__', '')}.{getattr(obj, '__qualname__', '')}"
            names = {f"{module_name}.{name}", real} | ({f"staq_sb3.{name}"} if exported else set())
            if not names & documented:
                missing.append(f"{module_name}.{name}")
    assert not missing, f"public names missing from the API reference: {missing}"


# ---------------------------------------------------------------------------------------------------- Can I use?
def can_i_use(page: Path) -> tuple[dict[str, str], dict[tuple[str, str], str]]:
    """The page's "Can I use?" section: ``{feature: mark}`` and ``{(space, "Action" | "Observation"): mark}``."""
    text = page.read_text(encoding="utf-8")
    section = text.split("Can I use?\n----------\n")[1].split("\nExample\n-------\n")[0]
    features = dict(re.findall(r"^- (.+?): (✔️|❌|❓)\s*$", section, flags=re.MULTILINE))
    spaces_ = {}
    for space, action, observation in re.findall(r"^(\w+)\s+(✔️|❌)\s+(✔️|❌)\s*$", section, flags=re.MULTILINE):
        spaces_[space, "Action"], spaces_[space, "Observation"] = action, observation
    return features, spaces_


class SpaceEnv(gym.Env):
    """Observations sampled from ``observation_space``, random rewards, 10-step episodes."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        self.observation_space, self.action_space, self._t = observation_space, action_space, 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        self._t = 0
        return self.observation_space.sample(), {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        self._t += 1
        return self.observation_space.sample(), float(self.np_random.random()), False, self._t >= 10, {}


BOX = spaces.Box(-1.0, 1.0, (3,), np.float32)
DISCRETE = spaces.Discrete(3)
OBSERVATION_SPACES = {
    "Discrete": spaces.Discrete(5),
    "Box": BOX,
    "MultiDiscrete": spaces.MultiDiscrete([3, 4]),
    "MultiBinary": spaces.MultiBinary(4),
    "Dict": spaces.Dict({"position": spaces.Box(-1.0, 1.0, (2,), np.float32), "mode": spaces.Discrete(3)}),
}
ACTION_SPACES = {
    "Discrete": DISCRETE,
    "Box": spaces.Box(-1.0, 1.0, (2,), np.float32),
    "MultiDiscrete": spaces.MultiDiscrete([2, 3]),
    "MultiBinary": spaces.MultiBinary(2),
    "Dict": spaces.Dict({"a": spaces.Discrete(2)}),
}
IMAGE = spaces.Box(0, 255, (36, 36, 3), np.uint8)  # channels last: SB3 transposes it
MINATAR_GRID = spaces.Box(0, 1, (10, 10, 4), bool)
TINY = {
    StaQ: dict(memory_size=2, policy_update_interval=20, learning_starts=10, buffer_size=200, batch_size=8),
    MDQN: dict(learning_starts=10, buffer_size=200, batch_size=8, target_update_interval=20),
}
NET = {"MlpPolicy": dict(net_arch=[8]), "MultiInputPolicy": dict(net_arch=[8])}
CNN = {
    StaQ: dict(features_extractor_kwargs=dict(features_dim=16)),
    MDQN: dict(features_extractor_kwargs=dict(features_dim=16), net_arch=[]),
}


def learn_and_predict(algo: type[BaseAlgorithm], env: Any, policy: str = "MlpPolicy", **kwargs: Any) -> BaseAlgorithm:
    policy_kwargs = dict(NET.get(policy, CNN[algo]))  # type: ignore[call-overload]
    model = algo(policy, env, seed=0, policy_kwargs=policy_kwargs, **{**TINY[algo], **kwargs}).learn(60)
    if isinstance(model, StaQ):
        assert len(model.actor) >= 1, "no policy update happened: the stack was not tried"
    env_ = model.get_env()
    assert env_ is not None
    obs = env_.reset()
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (env_.num_envs,) and all(env_.action_space.contains(int(a)) for a in actions)
    actions, _ = model.predict(obs, deterministic=False)
    assert actions.shape == (env_.num_envs,)
    return model


def try_space(algo: type[BaseAlgorithm], space: str, role: str) -> None:
    """Raises when the space is not supported: at construction (UnsupportedSpaceError) or later."""
    observation = OBSERVATION_SPACES[space] if role == "Observation" else BOX
    action = ACTION_SPACES[space] if role == "Action" else DISCRETE
    policy = "MultiInputPolicy" if isinstance(observation, spaces.Dict) else "MlpPolicy"
    learn_and_predict(algo, SpaceEnv(observation, action), policy)


def _make_env(observation: spaces.Space) -> Callable[[], gym.Env]:
    return lambda: SpaceEnv(observation, DISCRETE)


def _recurrent(algo: type[BaseAlgorithm]) -> None:
    assert not any("Lstm" in name or "Recurrent" in name for name in algo.policy_aliases)
    algo("MlpLstmPolicy", SpaceEnv(BOX, DISCRETE))  # SB3: "Policy MlpLstmPolicy unknown"


FEATURES: dict[str, Callable[[type[BaseAlgorithm]], Any]] = {
    "Recurrent policies": _recurrent,
    "Multi processing": lambda algo: learn_and_predict(
        algo, SubprocVecEnv([_make_env(BOX)] * 2, start_method="fork"), gradient_steps=-1
    ),
    "Vectorized environments (``n_envs > 1``)": lambda algo: learn_and_predict(
        algo, DummyVecEnv([_make_env(BOX)] * 3), gradient_steps=-1
    ),
    "``CnnPolicy`` (images, MinAtar grids)": lambda algo: (
        learn_and_predict(algo, SpaceEnv(IMAGE, DISCRETE), "CnnPolicy"),
        learn_and_predict(algo, SpaceEnv(MINATAR_GRID, DISCRETE), "CnnPolicy"),
    ),
    "``CnnPolicy`` (images)": lambda algo: learn_and_predict(algo, SpaceEnv(IMAGE, DISCRETE), "CnnPolicy"),
    "``MultiInputPolicy`` (Dict observations)": lambda algo: learn_and_predict(
        algo, SpaceEnv(spaces.Dict({"image": IMAGE, "vector": BOX}), DISCRETE), "MultiInputPolicy"
    ),
    'GPU (``device="cuda"``)': lambda algo: learn_and_predict(algo, SpaceEnv(BOX, DISCRETE), device="cuda"),
}
"""How each "Can I use?" feature is tried (a feature the pages add must be added here)."""

PAGES = {StaQ: DOCS / "modules" / "staq.rst", MDQN: DOCS / "modules" / "mdqn.rst"}
CELLS = [(algo, feature, mark) for algo, page in PAGES.items() for feature, mark in can_i_use(page)[0].items()] + [
    (algo, cell, mark) for algo, page in PAGES.items() for cell, mark in can_i_use(page)[1].items()
]


def test_the_can_i_use_tables_list_every_space_and_known_features() -> None:
    for algo, page in PAGES.items():
        features, cells = can_i_use(page)
        assert set(cells) == {(space, role) for space in OBSERVATION_SPACES for role in ("Action", "Observation")}
        assert {"Recurrent policies", "Multi processing", 'GPU (``device="cuda"``)'} <= set(features), algo
        assert set(features) <= set(FEATURES), f"{page.name}: features this test cannot try"


@pytest.mark.parametrize(
    ("algo", "cell", "mark"), CELLS, ids=[f"{algo.__name__}-{cell}-{mark}" for algo, cell, mark in CELLS]
)
def test_can_i_use_cell(algo: type[BaseAlgorithm], cell: Any, mark: str, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    if isinstance(cell, tuple):
        attempt = lambda: try_space(algo, *cell)  # noqa: E731
    else:
        attempt = lambda: FEATURES[cell](algo)  # noqa: E731
    if mark == "❓":  # expected to work, not verified by the project yet: tried where it can be
        if "cuda" in str(cell) and not th.cuda.is_available():
            pytest.skip("❓ on the page: no CUDA device here to try it on")
        attempt()
        return
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if mark == "✔️":
            attempt()
        else:
            expected = (UnsupportedSpaceError,) if isinstance(cell, tuple) else (ValueError, KeyError)
            with pytest.raises(expected):
                attempt()


# --------------------------------------------------------------------------------------------------- logger keys
class _Keys(KVWriter):
    def __init__(self) -> None:
        self.keys: set[str] = set()

    def write(self, key_values: dict[str, Any], key_excluded: dict[str, Any], step: int = 0) -> None:
        self.keys.update(key_values)


def _documented_train_keys(page: Path, start: str, end: str) -> set[str]:
    text = page.read_text(encoding="utf-8")
    return set(re.findall(r"``(train/\w+)``", text.split(start)[1].split(end)[0]))


@pytest.mark.parametrize("algo", [StaQ, MDQN])
def test_the_documented_train_keys_are_the_recorded_ones(algo: type[BaseAlgorithm], tmp_path: Path) -> None:
    if algo is StaQ:
        documented = _documented_train_keys(PAGES[StaQ], "Logger keys\n^^^^^^^^^^^\n", "\nCan I use?")
    else:
        documented = _documented_train_keys(PAGES[MDQN], "- Logger keys", "\nCan I use?")
    writer = _Keys()
    model = algo(
        "MlpPolicy", make_vec_env(lambda: SpaceEnv(BOX, DISCRETE)), policy_kwargs=NET["MlpPolicy"], **TINY[algo]
    )
    model.set_logger(Logger(folder=str(tmp_path), output_formats=[writer]))
    model.learn(60, log_interval=1)
    recorded = {key for key in writer.keys if key.startswith("train/")}
    assert documented == recorded


# ----------------------------------------------------------------------------------------------- hyperparameters
def _rst_table_rows(text: str) -> list[list[str]]:
    """The body rows of the tables in reStructuredText ``text``, as cell texts (docutils parses them)."""
    from docutils import nodes
    from docutils.core import publish_doctree

    tree = publish_doctree(text, settings_overrides={"report_level": 5, "halt_level": 5})
    return [
        [entry.astext() for entry in row.findall(nodes.entry)]
        for body in tree.findall(nodes.tbody)
        for row in body.findall(nodes.row)
    ]


def _default(text: str) -> Any:
    """A default as the table writes it: ``300``, ``500K``, ``1e-4``, ``True``, ``None (auto)``, a quoted string."""
    import ast

    text = text.strip().removesuffix(" (auto)")
    return int(text[:-1]) * 1000 if re.fullmatch(r"\d+K", text) else ast.literal_eval(text)


def test_the_hyperparameter_table_lists_every_staq_argument_with_its_default() -> None:
    import inspect

    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    page = PAGES[StaQ].read_text(encoding="utf-8")
    section = page.split("Hyperparameters\n^^^^^^^^^^^^^^^\n")[1].split("\nLogger keys\n")[0]
    signature = inspect.signature(StaQ.__init__).parameters
    listed = set()
    for names, defaults, _meaning in _rst_table_rows(section):
        arguments = re.split(r" / |, ", names)
        values = re.split(r" / |, ", defaults) if len(arguments) > 1 and defaults != "None (auto)" else [defaults]
        values = values * len(arguments) if len(values) == 1 else values
        for argument, value in zip(arguments, values, strict=True):
            assert argument in signature, f"the table lists {argument}, which StaQ does not take"
            listed.add(argument)
            if argument != "policy_kwargs":  # the table gives the network it builds, not the None it is passed
                assert _default(value) == signature[argument].default, f"{argument}: {value} on the page"
    own = set(signature) - set(inspect.signature(OffPolicyAlgorithm.__init__).parameters) - {"_init_setup_model"}
    assert len(listed) >= 20 and own <= listed, f"StaQ arguments missing from the table: {sorted(own - listed)}"


# ------------------------------------------------------------------------------------------------ the README
def _section(markdown: str, title: str) -> str:
    return markdown.split(f"\n## {title}\n")[1].split("\n## ")[0]


def test_the_readme_keeps_the_two_commands_ci_runs_and_its_links_resolve() -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    commands = re.findall(r"```bash\n(.*?)```", _section(readme, "Two commands"), flags=re.DOTALL)
    assert len(commands) == 2
    setup, test = (c.strip() for c in commands)
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert test in ci.splitlines()  # CI runs exactly the README's test command
    assert "pip install torch==2.13.0" in setup and 'pip install -e ".[dev]"' in setup  # and sets up as it says
    links = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", readme)
    local = [link for link in links if not re.match(r"\w+://", link)]
    assert local and all((ROOT / link).exists() for link in local), [
        link for link in local if not (ROOT / link).exists()
    ]
