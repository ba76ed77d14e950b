"""Tables of the benchmark, made from the repository's files when the docs are built (never copied into
the pages, so they follow the code and the committed results; a missing or malformed source fails the build).

``.. results-table:: PATH``: a committed benchmark table (``benchmark.report``'s ``results.csv``) as an
env x algorithm table of "final mean [95% bootstrap CI over seeds] (paper value)". ``PATH`` is relative to the page, as for
``csv-table``. Options: ``:algos:`` the column labels to show, in order (default: every label of the file,
the paper's algorithms first); ``:envs:`` the rows to show (default: every env of the file, in its order);
``:caption:``.

``.. markdown-table:: PATH``: a table of a committed markdown file (``benchmark.throughput``'s tables), the
file's first line as the caption. Options: ``:table:`` which table of the file (1 = the first, default).

``.. benchmark-presets::``: the presets of ``benchmark.presets.PRESETS`` (name, jobs, algorithms, envs,
seeds, budget, evaluation, and the overrides of the paper's configuration files).
"""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

from docutils import nodes
from docutils.parsers.rst import directives
from docutils.statemachine import StringList
from sphinx.application import Sphinx
from sphinx.util.docutils import SphinxDirective

PAPER_ORDER = ("staq", "ppo", "trpo", "mdqn", "dqn")
NAMES = {"staq": "StaQ", "ppo": "PPO", "trpo": "TRPO", "mdqn": "M-DQN", "dqn": "DQN"}
REQUIRED = ("env", "algo", "final_mean", "final_ci_low", "final_ci_high", "paper", "n_seeds")


def _number(text: str, digits: int) -> str:
    value = float(text)
    return "n/a" if math.isnan(value) else f"{value:.{digits}f}"


def _cell(row: dict[str, str]) -> str:
    mean = float(row["final_mean"])
    digits = 0 if abs(mean) >= 100 else 1  # as benchmark.report's summary (MinAtar returns are small)
    low, high = _number(row["final_ci_low"], digits), _number(row["final_ci_high"], digits)
    cell = f"{_number(row['final_mean'], digits)} [{low}, {high}]"
    paper = row["paper"].strip()
    if paper and not math.isnan(float(paper)):
        cell += f" (paper {float(paper):g})"
    return cell


def _label_key(label: str) -> tuple[int, str]:
    return (PAPER_ORDER.index(label), "") if label in PAPER_ORDER else (len(PAPER_ORDER), label)


class ResultsTable(SphinxDirective):
    required_arguments = 1
    has_content = False
    option_spec = {  # noqa: RUF012 (docutils' interface)
        "algos": directives.unchanged_required,
        "envs": directives.unchanged_required,
        "caption": directives.unchanged_required,
    }

    def run(self) -> list[nodes.Node]:
        rel_path, path = self.env.relfn2path(self.arguments[0], self.env.docname)
        self.env.note_dependency(rel_path)
        if not Path(path).is_file():
            raise self.error(f"results-table: no file {path}")
        with open(path, newline="", encoding="utf-8") as handle:
            rows = list(csv.DictReader(handle))
        if not rows or any(key not in rows[0] for key in REQUIRED):
            raise self.error(f"results-table: {path} has no rows or lacks one of the columns {REQUIRED}")
        by_cell = {(row["env"], row["algo"]): row for row in rows}
        envs = self.options.get("envs", "").split() or list(dict.fromkeys(row["env"] for row in rows))
        algos = self.options.get("algos", "").split() or sorted({row["algo"] for row in rows}, key=_label_key)
        for env in envs:
            if not any((env, algo) in by_cell for algo in algos):
                raise self.error(f"results-table: {path} has no row for env {env!r} and algos {algos}")
        seeds = sorted({by_cell[key]["n_seeds"] for key in by_cell if key[0] in envs and key[1] in algos})
        caption = self.options.get(
            "caption", f"Final return, mean [95% bootstrap CI] over {'/'.join(seeds)} seeds (paper, 5M steps)"
        )
        lines = [f".. list-table:: {caption}", "   :header-rows: 1", "   :widths: auto", ""]
        lines.append("   * - env")
        lines += [f"     - {NAMES.get(algo, algo)}" for algo in algos]
        for env in envs:
            lines.append(f"   * - {env}")
            lines += [f"     - {_cell(by_cell[env, algo]) if (env, algo) in by_cell else ''}" for algo in algos]
        container = nodes.container()
        self.state.nested_parse(StringList(lines, source=path), self.content_offset, container)
        return container.children


def _inline_markdown(text: str) -> str:
    """Markdown's inline code and emphasis as reStructuredText."""
    return re.sub(r"`([^`]+)`", r"``\1``", text.replace("|", "/"))


class MarkdownTable(SphinxDirective):
    required_arguments = 1
    has_content = False
    option_spec = {"table": directives.positive_int}  # noqa: RUF012 (docutils' interface)

    def run(self) -> list[nodes.Node]:
        rel_path, path = self.env.relfn2path(self.arguments[0], self.env.docname)
        self.env.note_dependency(rel_path)
        if not Path(path).is_file():
            raise self.error(f"markdown-table: no file {path}")
        lines = Path(path).read_text(encoding="utf-8").splitlines()
        tables: list[list[list[str]]] = []
        previous = ""
        for line in lines:
            if line.startswith("|"):
                if not previous.startswith("|"):
                    tables.append([])
                cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
                if not all(re.fullmatch(r":?-+:?", cell) for cell in cells):
                    tables[-1].append(cells)
            previous = line
        index = self.options.get("table", 1)
        if len(tables) < index or len(tables[index - 1]) < 2:
            raise self.error(f"markdown-table: {path} has no table {index}")
        header, *rows = tables[index - 1]
        caption = _inline_markdown(lines[0].strip()) if lines and not lines[0].startswith("|") else ""
        out = [f".. list-table:: {caption}", "   :header-rows: 1", "   :widths: auto", ""]
        for row in [header, *rows]:
            if len(row) != len(header):
                raise self.error(f"markdown-table: {path}, table {index}: a row of {len(row)} cells, not {len(header)}")
            out.append(f"   * - {_inline_markdown(row[0])}")
            out += [f"     - {_inline_markdown(cell)}" for cell in row[1:]]
        container = nodes.container()
        self.state.nested_parse(StringList(out, source=path), self.content_offset, container)
        return container.children


def _steps(n: int) -> str:
    return f"{n // 1_000_000}M" if n % 1_000_000 == 0 else f"{n // 1000}K" if n % 1000 == 0 else str(n)


def _seeds(seeds: tuple[int, ...]) -> str:
    contiguous = len(seeds) > 2 and list(seeds) == list(range(seeds[0], seeds[-1] + 1))
    return f"{seeds[0]}-{seeds[-1]}" if contiguous else ", ".join(map(str, seeds))


class BenchmarkPresets(SphinxDirective):
    has_content = False

    def run(self) -> list[nodes.Node]:
        from benchmark.presets import PRESETS  # the repository root is on sys.path (conf.py)

        lines = [
            ".. list-table:: Presets of ``python -m benchmark.run --preset NAME``",
            "   :header-rows: 1",
            "   :widths: auto",
            "",
        ]
        lines += ["   * - preset", "     - grid", "     - budget", "     - overrides of ``hyperparams/``"]
        for name, preset in PRESETS.items():
            grid = (
                f"{' '.join(f'``{a}``' for a in preset.algos)} x {', '.join(preset.envs)} x seeds "
                f"{_seeds(preset.seeds)} ({len(preset.jobs())} jobs)"
            )
            budget = (
                f"{_steps(preset.steps)} steps, evaluation every {_steps(preset.eval_freq)} over "
                f"{preset.eval_episodes} episodes"
            )
            overrides = "; ".join(
                f"{label}: " + " ".join(f"``{key}:{value}``" for key, value in values.items())
                for label, values in preset.overrides.items()
            )
            lines += [f"   * - ``{name}``", f"     - {grid}", f"     - {budget}", f"     - {overrides or 'none'}"]
        container = nodes.container()
        self.state.nested_parse(StringList(lines, source="benchmark/presets.py"), self.content_offset, container)
        return container.children


def setup(app: Sphinx) -> dict[str, object]:
    app.add_directive("results-table", ResultsTable)
    app.add_directive("markdown-table", MarkdownTable)
    app.add_directive("benchmark-presets", BenchmarkPresets)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
