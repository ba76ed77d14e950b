"""Packaging beyond setup.cfg: install ``staq_sb3_zoo.pth`` at the root of site-packages.

The ``.pth`` holds one line, ``import _staq_sb3_zoo_hook`` (the top-level module declared as
``py_modules`` in setup.cfg), which registers StaQ and MDQN with RL-Zoo when (and only when)
rl_zoo3 is imported (see ``_staq_sb3_zoo_hook.py``). setuptools puts no data file at the root
of site-packages by itself, so ``build_py`` copies the ``.pth`` there:

- wheel (``pip install .``): into ``build_lib``, the root of the wheel;
- PEP 660 editable wheel (``pip install -e .``): ``build_py`` copies nothing into ``build_lib``
  in editable mode, and ``editable_wheel`` ships only its own ``.pth`` from there; but it points
  the ``install`` command's ``install_lib`` at the root of the editable wheel being assembled
  (where it writes data and scripts too), so the file goes there.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

PTH = Path(__file__).resolve().parent / "staq_sb3_zoo.pth"


class build_py_with_pth(build_py):
    def run(self) -> None:
        super().run()
        if not PTH.is_file():
            raise FileNotFoundError(f"{PTH} is missing (add it to MANIFEST.in for sdists)")
        if self.editable_mode:
            target = self.get_finalized_command("install").install_lib
        else:
            target = self.build_lib
        self.copy_file(str(PTH), str(Path(target) / PTH.name), preserve_mode=False)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = super().get_outputs(include_bytecode)
        if self.editable_mode:  # not in build_lib: a strict editable link tree must not look for it
            return outputs
        return [*outputs, str(Path(self.build_lib) / PTH.name)]


setup(cmdclass={"build_py": build_py_with_pth})
