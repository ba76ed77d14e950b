"""``.. results-table:: PATH``: a committed benchmark table (``benchmark.report``'s ``results.csv``) as an
env x algorithm table of "final mean ± std (paper value)", read when the docs are built.

The numbers are never copied into the pages: a regenerated report changes the docs with it, and a
missing or malformed file fails the build. ``PATH`` is relative to the page, as for ``csv-table``.

Options: ``:algos:`` the column labels to show, in order (default: every label of the file, the paper's
algorithms first); ``:envs:`` the rows to show (default: every env of the file, in its order).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from docutils import nodes
from docutils.parsers.rst import directives
from docutils.statemachine import StringList
from sphinx.application import Sphinx
from sphinx.util.docutils import SphinxDirective

PAPER_ORDER = ("staq", "ppo", "trpo", "mdqn", "dqn")
NAMES = {"staq": "StaQ", "ppo": "PPO", "trpo": "TRPO", "mdqn": "M-DQN", "dqn": "DQN"}
REQUIRED = ("env", "algo", "final_mean", "final_std", "paper", "n_seeds")


def _number(text: str, digits: int) -> str:
    value = float(text)
    return "n/a" if math.isnan(value) else f"{value:.{digits}f}"


def _cell(row: dict[str, str]) -> str:
    mean = float(row["final_mean"])
    digits = 0 if abs(mean) >= 100 else 1  # as benchmark.report's summary (MinAtar returns are small)
    cell = f"{_number(row['final_mean'], digits)} ± {_number(row['final_std'], digits)}"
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
        caption = self.options.get("caption", f"Final return, mean ± std over {'/'.join(seeds)} seeds")
        lines = [f".. list-table:: {caption}", "   :header-rows: 1", ""]
        lines.append("   * - env")
        lines += [f"     - {NAMES.get(algo, algo)}" for algo in algos]
        for env in envs:
            lines.append(f"   * - {env}")
            lines += [f"     - {_cell(by_cell[env, algo]) if (env, algo) in by_cell else ''}" for algo in algos]
        container = nodes.container()
        self.state.nested_parse(StringList(lines, source=path), self.content_offset, container)
        return container.children


def setup(app: Sphinx) -> dict[str, object]:
    app.add_directive("results-table", ResultsTable)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
