"""Interpreter-start hook that makes RL-Zoo see StaQ and MDQN, with no wrapper script.

``staq_sb3_zoo.pth``, installed at the root of site-packages, holds the single line
``import _staq_sb3_zoo_hook``; Python's :mod:`site` runs it when any interpreter of that
environment starts. This module then only puts :class:`StaqZooFinder` at the front of
``sys.meta_path``. It imports nothing (``sys`` and ``os`` are loaded before ``.pth`` files are
read), so a process that never imports rl_zoo3 pays one ``in`` test on a 3-tuple per import.
It is a top-level module, not ``staq_sb3._zoo_hook``, because importing a submodule runs
``staq_sb3/__init__.py``, which imports torch: every Python start would pay for that.

When one of the rl_zoo3 modules in :data:`WATCHED` is imported, the finder asks the other finders
for its spec and wraps the loader: the module is loaded as usual (``__loader__`` and
``__spec__.loader`` are the real loader again before its code runs) and, right after its own code
ran, :func:`staq_sb3.zoo.patch_module` adds our entries to it (documented in
:mod:`staq_sb3.zoo`). A failing patch warns and leaves rl_zoo3 usable for its own algorithms.

Set ``STAQ_SB3_NO_ZOO_HOOK=1`` to switch the hook off; ``staq_sb3.zoo.register()`` and
``python -m staq_sb3.zoo`` still work then.
"""

import os
import sys

# Every rl_zoo3 entry point imports the package, whose __init__ imports rl_zoo3.utils, so
# rl_zoo3.utils covers rl_zoo3.import_envs (and every env lookup) too.
WATCHED = ("rl_zoo3.utils", "rl_zoo3.hyperparams_opt", "rl_zoo3.exp_manager")


def _patch(name: str, module: object) -> None:
    try:
        from staq_sb3.zoo import patch_module

        patch_module(name, module, strict=False)
    except Exception as exc:  # never break rl_zoo3 for its own algorithms
        import warnings

        warnings.warn(
            f"staq_sb3: could not extend {name} for RL-Zoo: {exc!r}",
            RuntimeWarning,
            stacklevel=2,
        )


class _PatchAfterExec:
    """Loader proxy: runs the real loader's ``exec_module``, then :func:`_patch`."""

    def __init__(self, loader, name: str) -> None:
        self._loader = loader
        self._name = name

    def __getattr__(self, attr: str):
        return getattr(self._loader, attr)

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module) -> None:
        # The module must look normally loaded: drop the proxy before its own code runs.
        module.__loader__ = self._loader
        if getattr(module, "__spec__", None) is not None:
            module.__spec__.loader = self._loader
        self._loader.exec_module(module)
        _patch(self._name, module)


class StaqZooFinder:
    """``sys.meta_path`` finder that only reacts to the module names in :data:`WATCHED`."""

    def __init__(self) -> None:
        self._resolving: set[str] = set()

    def find_spec(self, fullname: str, path=None, target=None):
        if fullname not in WATCHED or fullname in self._resolving:
            return None
        # guard against recursion: the other finders may call back into sys.meta_path
        self._resolving.add(fullname)
        try:
            spec = None
            for finder in sys.meta_path:
                if finder is self or not hasattr(finder, "find_spec"):
                    continue
                spec = finder.find_spec(fullname, path, target)
                if spec is not None:
                    break
        finally:
            self._resolving.discard(fullname)
        loader = getattr(spec, "loader", None)
        if loader is None or not hasattr(loader, "exec_module"):
            return None
        spec.loader = _PatchAfterExec(loader, fullname)
        return spec


def install() -> None:
    """Install the finder once; patch the watched modules that are already imported."""
    if os.environ.get("STAQ_SB3_NO_ZOO_HOOK", "") not in ("", "0"):
        return
    if not any(type(finder).__name__ == "StaqZooFinder" for finder in sys.meta_path):
        sys.meta_path.insert(0, StaqZooFinder())
    for name in WATCHED:
        if name in sys.modules:  # imported before this hook ran (e.g. by a sitecustomize)
            _patch(name, sys.modules[name])


install()
