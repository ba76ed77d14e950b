"""Jobs of a benchmark grid: identity, directory layout and the RL-Zoo command line.

A :class:`Job` is one RL-Zoo training run: an algorithm *label* (``"staq"``, ``"ppo"``, or an ablation
label such as ``"staq-M50"``), the zoo algorithm it runs (``"staq"``), an environment id, a seed, a
step budget, the evaluation protocol, and the ``--hyperparams`` overrides it adds to the config file.
Its identity maps to a deterministic directory under a run's ``jobs/`` folder::

    RUN_DIR/
      .lock                                               # held by the running benchmark.run (flock)
      invocations.jsonl                                   # one line per benchmark.run invocation
      jobs/<env-slug>/<label>/seed-<S>_steps-<N>_<hash8>/  # one per job
        job.lock                                          # held while a process runs the job (flock)
        job.json                                          # identity + command (written at start)
        stdout.log, stderr.log                            # the zoo process' output
        zoo/<algo>/<env-slug>_1/evaluations.npz           # RL-Zoo's EvalCallback (``-f zoo``)
        DONE.json | FAILED.json                           # outcome markers (see launchers.py)
      attempts/<same relative path>/<UTC time>/           # earlier partial or failed attempts

``hash8`` digests the whole identity (overrides and evaluation protocol included), so two jobs that
differ in anything that changes their result never share a directory.

:func:`build_command` is the single place where the zoo command line is built.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "CHECKPOINT_DIR",
    "DEFAULT_ENTRY_POINT",
    "FALLBACK_ENTRY_POINT",
    "PROJECT_ROOT",
    "RESUMABLE_ALGOS",
    "CheckpointPolicy",
    "Job",
    "build_command",
    "checkpoints_job",
    "conf_name",
    "env_slug",
    "env_unavailable_reason",
    "expand_grid",
    "job_conf_file",
    "parse_algo_label",
    "parse_overrides",
    "resolve_conf_file",
    "resolve_entry_point",
    "unknown_env_message",
]

PROJECT_ROOT: Path = Path(__file__).resolve().parent.parent
"""Root of the source tree (holds ``staq_sb3/``, ``hyperparams/`` and ``benchmark/``)."""

DEFAULT_ENTRY_POINT = "staq_sb3.zoo"
"""Module run as ``python -m MODULE train ...``: registers staq/mdqn into RL-Zoo, then dispatches."""

FALLBACK_ENTRY_POINT = "rl_zoo3.train"
"""Plain RL-Zoo training script (no staq/mdqn), used when :data:`DEFAULT_ENTRY_POINT` is missing."""

_ABLATION_M = re.compile(r"^(?P<algo>[a-z0-9_]+)-M(?P<m>\d+)$")
_CNN_SUFFIX = "-cnn"
STACK_DTYPE_SUFFIXES = {"-f16": "float16", "-bf16": "bfloat16"}
"""Label suffixes of StaQ's half-precision stacks: ``"staq-f16"`` runs ``staq`` with ``stack_dtype='float16'``."""
_LABEL = re.compile(r"^[A-Za-z0-9_.+-]+$")


def env_slug(env_id: str) -> str:
    """File-system name of an env id, as RL-Zoo writes it: ``"MinAtar/Breakout-v1"`` -> ``"MinAtar-Breakout-v1"``."""
    return env_id.replace("/", "-")


def parse_algo_label(label: str) -> tuple[str, dict[str, str]]:
    """Split an algorithm label into the zoo algorithm and the overrides the label implies.

    ``"ppo"`` -> ``("ppo", {})``; a memory-ablation label ``"staq-M50"`` -> ``("staq", {"memory_size": "50"})``;
    a half-precision stack ``"staq-f16"`` -> ``("staq", {"stack_dtype": "'float16'"})`` (``-bf16``: bfloat16);
    a conv-network label ``"dqn-cnn"`` -> ``("dqn", {})`` (its configuration file is another one: see
    :func:`conf_name`). Suffixes combine in that order: ``"staq-M50-f16-cnn"``.

    :param label: algorithm label (letters, digits, ``_ . + -``)
    :return: ``(algo, overrides)``, override values being Python expressions as ``--hyperparams`` takes them
    :raises ValueError: if the label contains other characters
    """
    if not _LABEL.match(label):
        raise ValueError(f"algorithm label {label!r}: only letters, digits and '_.+-' are allowed")
    label = label.removesuffix(_CNN_SUFFIX)
    implied: dict[str, str] = {}
    for suffix, dtype in STACK_DTYPE_SUFFIXES.items():
        if label.endswith(suffix):
            label, implied = label.removesuffix(suffix), {"stack_dtype": repr(dtype)}
    match = _ABLATION_M.match(label)
    if match:
        return match["algo"], {"memory_size": match["m"], **implied}
    return label, implied


def conf_name(label: str) -> str:
    """Stem of the configuration file a label runs with: ``hyperparams/<stem>.yml``.

    The zoo algorithm's own file (``"staq-M50"`` -> ``"staq"``), except for a ``-cnn`` label, which takes the
    algorithm's CnnPolicy file (``"dqn-cnn"`` -> ``"dqn_cnn"``: ``hyperparams/dqn_cnn.yml``).
    """
    algo, _ = parse_algo_label(label)
    return f"{algo}_cnn" if label.endswith(_CNN_SUFFIX) else algo


def parse_overrides(items: Iterable[str]) -> dict[str, str]:
    """Parse ``key:value`` strings (RL-Zoo ``--hyperparams`` syntax) into a dict; values stay Python expressions.

    :raises ValueError: if an item has no ``:`` or an empty key
    """
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition(":")
        if not sep or not key or not value:
            raise ValueError(f"hyperparameter override {item!r}: expected 'key:value', e.g. 'learning_starts:1000'")
        out[key] = value
    return out


@dataclass(frozen=True)
class Job:
    """One RL-Zoo training run.

    :param label: algorithm label shown in reports (``"staq"``, ``"staq-M50"``)
    :param algo: RL-Zoo algorithm name (``--algo``)
    :param env: Gymnasium env id (``--env``)
    :param seed: random seed (``--seed``)
    :param steps: training budget in environment steps (``-n``)
    :param eval_freq: evaluate every this many environment steps (``--eval-freq``)
    :param eval_episodes: episodes per evaluation (``--eval-episodes``)
    :param hyperparams: ``--hyperparams`` overrides as sorted ``(key, python-expression)`` pairs
    """

    label: str
    algo: str
    env: str
    seed: int
    steps: int
    eval_freq: int
    eval_episodes: int
    hyperparams: tuple[tuple[str, str], ...] = field(default=())

    def __post_init__(self) -> None:
        if self.steps <= 0:
            raise ValueError(f"Job.steps must be > 0, got {self.steps}")
        if not 0 < self.eval_freq <= self.steps:
            raise ValueError(
                f"Job.eval_freq must be in (0, steps={self.steps}] so that at least one evaluation is written, "
                f"got {self.eval_freq}"
            )
        if self.eval_episodes <= 0:
            raise ValueError(f"Job.eval_episodes must be > 0, got {self.eval_episodes}")
        if self.seed < 0:
            raise ValueError(f"Job.seed must be >= 0, got {self.seed}")

    @classmethod
    def make(
        cls,
        label: str,
        env: str,
        seed: int,
        steps: int,
        eval_freq: int,
        eval_episodes: int,
        hyperparams: Mapping[str, str] | None = None,
    ) -> Job:
        """Build a job from a label: the label's implied overrides are merged under ``hyperparams``."""
        algo, implied = parse_algo_label(label)
        merged = {**(hyperparams or {}), **implied}
        return cls(
            label=label,
            algo=algo,
            env=env,
            seed=int(seed),
            steps=int(steps),
            eval_freq=int(eval_freq),
            eval_episodes=int(eval_episodes),
            hyperparams=tuple(sorted((str(k), str(v)) for k, v in merged.items())),
        )

    def identity(self) -> dict[str, Any]:
        """JSON-able identity of the job (what :meth:`digest` hashes and ``job.json`` stores)."""
        data = asdict(self)
        data["hyperparams"] = dict(self.hyperparams)
        return data

    @classmethod
    def from_identity(cls, data: Mapping[str, Any]) -> Job:
        """Inverse of :meth:`identity`."""
        return cls(
            label=str(data["label"]),
            algo=str(data["algo"]),
            env=str(data["env"]),
            seed=int(data["seed"]),
            steps=int(data["steps"]),
            eval_freq=int(data["eval_freq"]),
            eval_episodes=int(data["eval_episodes"]),
            hyperparams=tuple(sorted((str(k), str(v)) for k, v in dict(data.get("hyperparams", {})).items())),
        )

    def digest(self) -> str:
        """8 hex digits of the SHA-1 of the canonical JSON identity."""
        blob = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha1(blob.encode()).hexdigest()[:8]

    @property
    def relpath(self) -> str:
        """Directory of the job relative to ``RUN_DIR/jobs`` (POSIX separators)."""
        return f"{env_slug(self.env)}/{self.label}/seed-{self.seed}_steps-{self.steps}_{self.digest()}"

    @property
    def name(self) -> str:
        """Short human-readable name: ``"CartPole-v1 staq seed 0"``."""
        return f"{self.env} {self.label} seed {self.seed}"


def expand_grid(
    algos: Sequence[str],
    envs: Sequence[str],
    seeds: Sequence[int],
    steps: int,
    eval_freq: int,
    eval_episodes: int,
    overrides: Mapping[str, Mapping[str, str]] | None = None,
) -> list[Job]:
    """All (algo label, env, seed) combinations as jobs, env-major then label then seed.

    :param overrides: ``--hyperparams`` per key, where a key is an algorithm label (``"staq-M50"``), a zoo
        algorithm (``"staq"``, applies to every label running it) or ``"*"`` (every job); more specific keys win
    """
    overrides = overrides or {}
    jobs: list[Job] = []
    for env in envs:
        for label in algos:
            algo, _ = parse_algo_label(label)
            merged: dict[str, str] = {}
            for key in ("*", algo, label):
                merged.update(overrides.get(key, {}))
            for seed in seeds:
                jobs.append(Job.make(label, env, seed, steps, eval_freq, eval_episodes, merged))
    if len({job.relpath for job in jobs}) != len(jobs):
        raise ValueError("the grid contains duplicate jobs (repeated algos, envs or seeds?)")
    return jobs


def env_unavailable_reason(env_id: str) -> str | None:
    """Why ``env_id`` cannot run in this Python environment (missing optional package), or ``None``.

    Only the optional dependencies of the paper's suite and Atari are checked (Box2D, MuJoCo, MinAtar, ale-py).
    """
    needs: list[tuple[str, str]] = []
    if env_id.startswith(("LunarLander", "BipedalWalker", "CarRacing")):
        needs.append(("Box2D", "box2d (pip install 'gymnasium[box2d]')"))
    if env_id.startswith("Discrete") and env_id.endswith(("-v4", "-v5")):
        needs.append(("mujoco", "mujoco (pip install mujoco)"))
    if env_id.startswith("MinAtar/"):
        needs.append(("minatar", "minatar (pip install minatar)"))
    if env_id.startswith("ALE/"):
        needs.append(("ale_py", "ale-py (pip install -e '.[atari]')"))
    for module, package in needs:
        if importlib.util.find_spec(module) is None:
            return f"{env_id} needs {package}, which is not installed"
    return None


def unknown_env_message(env_id: str) -> str | None:
    """Why ``env_id`` is no registered Gymnasium id (naming the nearest registered ones), or ``None`` if it is.

    Registered: Gymnasium's own ids, this package's (:func:`staq_sb3.envs.register_envs`), the Arcade Learning
    Environment's when ``ale_py`` is installed, and RL-Zoo's (``rl_zoo3.import_envs``). An id with a module
    (``"my_pkg.envs:MyEnv-v0"``) is left to ``gym.make``.
    """
    import difflib

    import gymnasium as gym

    if ":" in env_id:
        return None
    if env_id in gym.envs.registry:
        return None
    root = str(PROJECT_ROOT)
    if root not in sys.path:
        sys.path.insert(0, root)
    for module in ("staq_sb3.envs", "ale_py", "rl_zoo3.import_envs"):
        try:
            imported = importlib.import_module(module)
        except Exception:  # an optional package that is missing or broken registers nothing
            continue
        if module == "staq_sb3.envs":
            imported.register_envs()
        elif module == "ale_py":
            gym.register_envs(imported)
        if env_id in gym.envs.registry:
            return None
    nearest = difflib.get_close_matches(env_id, list(gym.envs.registry), n=3, cutoff=0.6)
    hint = f"; the nearest registered ids: {', '.join(nearest)}" if nearest else ""
    return f"{env_id!r} is not a registered environment id{hint}"


def resolve_entry_point(entry_point: str = "auto") -> str:
    """The module run as ``python -m MODULE train``: ``"auto"`` picks :data:`DEFAULT_ENTRY_POINT` when importable.

    :param entry_point: ``"auto"`` or an explicit module name (e.g. ``"rl_zoo3.train"``)
    """
    if entry_point != "auto":
        return entry_point
    root = str(PROJECT_ROOT)
    added = root not in sys.path
    if added:
        sys.path.insert(0, root)
    try:
        found = importlib.util.find_spec(DEFAULT_ENTRY_POINT) is not None
    except ModuleNotFoundError:
        found = False
    finally:
        if added:
            sys.path.remove(root)
    return DEFAULT_ENTRY_POINT if found else FALLBACK_ENTRY_POINT


def resolve_conf_file(algo: str, project_root: Path = PROJECT_ROOT) -> Path | None:
    """Our paper config ``hyperparams/<algo>.yml`` if it exists, else ``None`` (RL-Zoo's own default file).

    :param algo: zoo algorithm name (``"staq"``, ``"ppo"``...)
    :param project_root: where ``hyperparams/`` lives (the source tree)
    """
    candidate = project_root / "hyperparams" / f"{algo}.yml"
    if candidate.is_file():
        return candidate
    try:  # installed package: hyperparams/ ships as staq_sb3.hyperparams
        spec = importlib.util.find_spec("staq_sb3.hyperparams")
    except ModuleNotFoundError:
        spec = None
    for location in (spec.submodule_search_locations or []) if spec is not None else []:
        installed = Path(location) / f"{algo}.yml"
        if installed.is_file():
            return installed
    return None


def job_conf_file(job: Job, project_root: Path = PROJECT_ROOT) -> Path | None:
    """The ``--conf-file`` of ``job``: :func:`resolve_conf_file` of its label's :func:`conf_name`.

    :raises FileNotFoundError: a ``-cnn`` label whose file does not exist (falling back to RL-Zoo's default
        file would silently train the MLP configuration)
    """
    name = conf_name(job.label)
    conf = resolve_conf_file(name, project_root)
    if conf is None and name != job.algo:
        raise FileNotFoundError(
            f"algorithm label {job.label!r} needs hyperparams/{name}.yml, which does not exist "
            f"(labels ending in {_CNN_SUFFIX!r} take the algorithm's CnnPolicy configuration file)"
        )
    return conf


RESUMABLE_ALGOS = frozenset({"staq", "mdqn", "dqn", "qrdqn", "sac", "td3", "tqc", "ddpg", "crossq"})
"""Zoo algorithms a job checkpoints and resumes (SB3's off-policy ones, :mod:`staq_sb3.resume`); the others
(PPO, TRPO, A2C) start again from step 0 when stopped."""

CHECKPOINT_DIR = "checkpoints"
"""A resumable job's checkpoints, in its directory (never archived)."""


@dataclass(frozen=True)
class CheckpointPolicy:
    """When a resumable job writes a checkpoint (besides SIGTERM / SIGINT, which always write one).

    :param every_steps: environment steps between checkpoints (0: none by steps)
    :param every_seconds: wall-clock seconds between checkpoints (0: none by time)
    """

    every_steps: int = 25_000
    every_seconds: float = 600.0

    def callback_override(self) -> str:
        """The ``--hyperparams`` item that adds :class:`staq_sb3.resume.ResumableCheckpoint` to a zoo job."""
        options = {
            "path": CHECKPOINT_DIR,
            "every_steps": self.every_steps,
            "every_seconds": self.every_seconds,
            "rewind_stdout": True,
        }
        return f"callback:[{{'staq_sb3.resume.ResumableCheckpoint': {options!r}}}]"


def checkpoints_job(job: Job, entry_point: str, checkpoint: CheckpointPolicy | None) -> bool:
    """Whether ``job`` runs with checkpoints: a policy is given, the algorithm is resumable, staq_sb3 is there."""
    return checkpoint is not None and job.algo in RESUMABLE_ALGOS and entry_point == DEFAULT_ENTRY_POINT


def build_command(
    job: Job,
    zoo_dir: Path,
    python: str = sys.executable,
    entry_point: str = DEFAULT_ENTRY_POINT,
    conf_file: Path | None = None,
    num_threads: int = 1,
    checkpoint: CheckpointPolicy | None = None,
) -> list[str]:
    """The RL-Zoo training command of ``job`` (the only place a zoo command line is built).

    ``python -m staq_sb3.zoo train --algo A --env E --seed S -n STEPS --eval-freq F --eval-episodes K
    -f ZOO_DIR --num-threads 1 [--conf-file C] [--hyperparams k:v ...]``

    :param job: the job
    :param zoo_dir: RL-Zoo log folder (``-f``); EvalCallback writes ``ZOO_DIR/<algo>/<env-slug>_1/evaluations.npz``
    :param python: interpreter to run
    :param entry_point: module run with ``-m``; ``staq_sb3.zoo`` takes the ``train`` sub-command, a plain
        RL-Zoo script (``rl_zoo3.train``) does not
    :param conf_file: ``--conf-file`` (``None``: RL-Zoo's default ``hyperparams/<algo>.yml``)
    :param num_threads: torch threads of the process (``--num-threads``)
    :param checkpoint: resumable algorithms (:data:`RESUMABLE_ALGOS`) add a ``ResumableCheckpoint`` callback
        writing to ``checkpoints/`` in the job's directory (the command's working directory); not part of the
        job's identity (it changes when the run is saved, not what it computes)
    :return: argv list
    :raises ValueError: a job whose overrides set ``callback`` itself, with checkpoints asked for
    """
    cmd = [python, "-m", entry_point]
    if entry_point == DEFAULT_ENTRY_POINT:
        cmd.append("train")
    cmd += [
        "--algo", job.algo,
        "--env", job.env,
        "--seed", str(job.seed),
        "-n", str(job.steps),
        "--eval-freq", str(job.eval_freq),
        "--eval-episodes", str(job.eval_episodes),
        "-f", str(zoo_dir),
        "--num-threads", str(num_threads),
    ]  # fmt: skip
    if conf_file is not None:
        cmd += ["--conf-file", str(conf_file)]
    overrides = [f"{key}:{value}" for key, value in job.hyperparams]
    if checkpoints_job(job, entry_point, checkpoint):
        assert checkpoint is not None
        if any(key == "callback" for key, _ in job.hyperparams):
            raise ValueError(f"{job.name}: its callback override leaves no room for checkpoints (--checkpoint-every 0)")
        overrides.append(checkpoint.callback_override())
    if overrides:
        cmd += ["--hyperparams", *overrides]
    return cmd
