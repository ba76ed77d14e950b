"""Sphinx configuration of the staq_sb3 documentation.

Build (warnings are errors; offline: no intersphinx, nothing is fetched at build time)::

    python -m sphinx -W --keep-going -b html docs docs/_build/html

``tests/test_docs.py`` runs the same build and executes every code block of these pages.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
# The package from this source tree (also when another staq_sb3 is installed), and the local extensions
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(DOCS / "_ext"))

import staq_sb3  # noqa: E402

# -- Project information -----------------------------------------------------------------------------
project = "staq_sb3"
author = "staq_sb3 contributors"
copyright = "2026, staq_sb3 contributors"
release = staq_sb3.__version__
version = release

# -- General configuration ---------------------------------------------------------------------------
extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.viewcode",
    "benchmark_tables",  # docs/_ext/benchmark_tables.py: tables read from benchmark/ when the docs are built
]
templates_path: list[str] = []
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
source_suffix = {".rst": "restructuredtext"}
root_doc = "index"
language = "en"
pygments_style = "sphinx"

# Every reference to an object of this package must resolve (a renamed or removed class fails the build);
# references to other libraries are not checked (there is no intersphinx: the build stays offline).
nitpicky = True
nitpick_ignore_regex = [
    (r"py:.*", r"(?!staq_sb3\b).*"),
    # type variables (``F``, ``T``, ``SelfStaQ``) and private helpers that signatures name
    (r"py:.*", r"staq_sb3(\.\w+)*\.(_\w+|[A-Z]|Self\w+)"),
]

autodoc_member_order = "bysource"
autodoc_typehints = "signature"
autodoc_preserve_defaults = True
autosummary_generate = False

# -- HTML output -------------------------------------------------------------------------------------
# SB3's theme when it is installed (the docs extra), Sphinx's built-in theme otherwise
html_theme = "sphinx_rtd_theme" if importlib.util.find_spec("sphinx_rtd_theme") else "alabaster"
html_static_path: list[str] = []
html_title = f"staq_sb3 {release}"
htmlhelp_basename = "staq_sb3doc"
