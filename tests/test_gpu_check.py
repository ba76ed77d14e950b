"""The GPU check (benchmark/gpu_check.sh) and its wheels (benchmark/gpu_wheels.py), tested without a GPU."""

import ast
import os
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from packaging.requirements import Requirement

from benchmark import gpu_wheels

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "benchmark" / "gpu_check.sh"
STEPS = ["install", "package", "pip-check", "imports", "learn", "tests", "throughput", "throughput-learn"]


def run_check(tmp_path: Path, *args: str, python: str = sys.executable) -> subprocess.CompletedProcess:
    wheels = tmp_path / "whl"
    wheels.mkdir(exist_ok=True)
    (wheels / "fake-1.0-py3-none-any.whl").touch()
    env = os.environ | {
        "OUT": str(tmp_path / "out"),
        "PYTHON": python,
        "WHEELS": str(wheels),
        "SITE": str(tmp_path / "site"),
    }
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=60)


def test_script_parses():
    subprocess.run(["bash", "-n", str(SCRIPT)], check=True)


def test_dry_run_lists_every_step_with_existing_tests_and_known_sections_inside_ten_minutes(tmp_path):
    proc = run_check(tmp_path, "--dry-run")
    assert proc.returncode == 0, proc.stderr
    rows = [re.match(r"(\S+)\s+(\d+)s\s+(.*)", line) for line in proc.stdout.splitlines()]
    assert all(rows), proc.stdout
    assert [r[1] for r in rows] == STEPS
    assert sum(int(r[2]) for r in rows) <= 570  # the device call's timeout_s is 600
    assert not (tmp_path / "out").exists()  # a dry run writes nothing
    commands = {r[1]: r[3] for r in rows}
    test_files = [w for w in commands["tests"].split() if w.startswith("tests/")]
    assert {"tests/test_stacked.py", "tests/test_buffers.py", "tests/test_staq.py", "tests/test_kernels.py"} <= set(
        test_files
    )
    assert all((ROOT / f).is_file() for f in test_files)
    # each --only section named must be one that benchmark.throughput runs (it refuses others)
    known = _throughput_sections()
    for name in ("throughput", "throughput-learn"):
        only = commands[name].split("--only ")[1].split(" --")[0].split()
        assert only and set(only) <= set(known), (name, only, known)
        assert "--device cuda" in commands[name]


def test_a_failing_step_is_recorded_and_the_others_still_run(tmp_path):
    # a stand-in Python: the audit (pip-check) fails with status 3, everything else succeeds at once
    fake = tmp_path / "python"
    fake.write_text('#!/bin/bash\n[[ " $* " == *" --audit "* ]] && exit 3\n[ "$1" = - ] && cat >/dev/null\nexit 0\n')
    fake.chmod(0o755)
    proc = run_check(tmp_path, python=str(fake))
    assert proc.returncode == 1, proc.stdout + proc.stderr
    summary = (tmp_path / "out" / "summary.txt").read_text()
    status = dict(re.findall(r"^(\S+)\s+rc=(\S+)", summary, re.M))
    assert list(status) == STEPS
    assert status == {step: "3" if step == "pip-check" else "0" for step in STEPS}
    assert summary.rstrip().endswith("overall: FAILED")
    assert proc.stdout.rstrip().endswith("overall: FAILED")  # the summary closes the output
    assert len(list((tmp_path / "out").iterdir())) <= 8  # what the device tool returns


def test_bad_argument_is_refused(tmp_path):
    proc = run_check(tmp_path, "--fast")
    assert proc.returncode == 2
    assert "argument=--fast is invalid" in proc.stderr


def make_wheel(folder: Path, name: str, version: str, requires: list[str]) -> None:
    with zipfile.ZipFile(folder / f"{name}-{version}-py3-none-any.whl", "w") as whl:
        lines = [f"Name: {name}", f"Version: {version}", *(f"Requires-Dist: {r}" for r in requires)]
        whl.writestr(f"{name}-{version}.dist-info/METADATA", "\n".join(lines) + "\n")


def test_requirement_markers_are_evaluated_for_the_gpu_machine():
    box2d = Requirement('box2d==2.3.10; python_version < "3.14" and extra == "box2d"')
    assert gpu_wheels.applies(box2d, {"box2d"})
    assert not gpu_wheels.applies(box2d, set())
    assert not gpu_wheels.applies(Requirement('tomli; python_version < "3.11"'), set())
    assert not gpu_wheels.applies(Requirement('pywin32; sys_platform == "win32"'), set())


def test_closure_carries_what_the_image_lacks_or_has_in_another_version(tmp_path, monkeypatch):
    roots = [Requirement("alpha[x]>=1"), Requirement("numpy<2"), Requirement("torch>=2.3")]
    monkeypatch.setattr(gpu_wheels, "install_requires", lambda: roots)
    make_wheel(
        tmp_path, "alpha", "1.0", ['beta>=2; extra == "x"', 'gamma; python_version < "3.11"', "requests", "moviepy"]
    )
    make_wheel(tmp_path, "beta", "2.1", ["pandas"])
    make_wheel(tmp_path, "numpy", "1.26.4", [])  # the image's 2.5.2 does not fit numpy<2
    closure = gpu_wheels.gather(tmp_path, check_only=True)
    assert closure.pins == {"alpha": "1.0", "beta": "2.1", "numpy": "1.26.4"}
    assert {req for _, req in closure.image} == {"requests", "pandas", "torch>=2.3"}
    assert closure.left_out == {("alpha", "moviepy")}
    (tmp_path / "beta-2.1-py3-none-any.whl").unlink()
    with pytest.raises(SystemExit, match="beta"):
        gpu_wheels.gather(tmp_path, check_only=True)
    monkeypatch.setattr(gpu_wheels, "install_requires", lambda: [Requirement("torch<2")])
    with pytest.raises(SystemExit, match="torch"):  # never carried: the machine's CUDA build
        gpu_wheels.gather(tmp_path, check_only=True)


def test_audit_fails_on_an_unmet_requirement_of_a_carried_package(tmp_path):
    def audit(site: Path) -> subprocess.CompletedProcess:
        env = os.environ | {"PYTHONPATH": f"{ROOT}{os.pathsep}{site}"}
        cmd = [sys.executable, "-m", "benchmark.gpu_wheels", "--audit", str(site)]
        return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=ROOT, timeout=120)

    empty = tmp_path / "empty"
    empty.mkdir()
    assert audit(empty).returncode == 0, audit(empty).stdout
    site = tmp_path / "site"
    info = site / "carriedpkg-1.0.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text("Name: carriedpkg\nVersion: 1.0\nRequires-Dist: no-such-package-xyz>=1\n")
    proc = audit(site)
    assert proc.returncode == 1
    assert "PROBLEM: carriedpkg 1.0 requires no-such-package-xyz" in proc.stdout


def _throughput_sections() -> tuple[str, ...]:
    tree = ast.parse((ROOT / "benchmark" / "throughput.py").read_text())
    targets = [(n.targets[0], n.value) for n in tree.body if isinstance(n, ast.Assign)]
    (value,) = [v for t, v in targets if isinstance(t, ast.Name) and t.id == "SECTIONS"]
    return ast.literal_eval(value)


def test_throughput_refuses_an_unknown_section():
    proc = subprocess.run(
        [sys.executable, "-m", "benchmark.throughput", "--only", "acting", "gpus"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "invalid choice: 'gpus'" in proc.stderr, proc.stderr
