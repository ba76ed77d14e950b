#!/usr/bin/env bash
# Proof, on a machine without a GPU, that .whl (benchmark/gpu_wheels.py) completes the GPU image offline:
#
#   bash benchmark/gpu_wheels_check.sh [PYTHON3.12]     # default /root/.pyenv/versions/3.12.1/bin/python3
#
# 1. a fresh Python 3.12 venv that holds only what the GPU image is counted on for (.whl/image-pins.txt,
#    from PyPI: numpy at the image's 2.5.2, the others at the versions tested here, since KINDS.md does
#    not give theirs) and torch as installed metadata alone, at the image's 2.11.0+cu130 (no module:
#    PyPI's torch for 3.12 is a multi-GB CUDA build);
# 2. benchmark/gpu_check.sh --install-only in it: the machine's install step (.whl into $SITE with
#    --no-index --no-deps), `pip install --no-index --no-build-isolation --no-deps -e .`, and the audit
#    (`pip check`: every requirement of staq_sb3 and of the carried packages met, but moviepy);
# 3. pip's own offline resolution of staq_sb3's requirements in the venv as the image leaves it:
#    `pip install --dry-run --no-index --find-links .whl`, with an empty stand-in wheel for moviepy
#    (required by huggingface_sb3, not carried: benchmark/gpu_wheels.py NOT_CARRIED);
# 4. the carried packages that run without torch, imported and used from $SITE: MuJoCo Hopper, Box2D
#    LunarLander, MinAtar, an Optuna study in SQLite (SQLAlchemy, Alembic), huggingface_hub, pygame.
# What needs torch (staq_sb3, SB3, the tests) is not run here; gpu_check.sh --rehearse runs it on the CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
PY312=${1:-/root/.pyenv/versions/3.12.1/bin/python3}
SIM=/tmp/staq-gpu-sim
rm -rf "$SIM" && mkdir -p "$SIM"
[ -f .whl/image-pins.txt ] || { echo ".whl/image-pins.txt is missing: run python -m benchmark.gpu_wheels" >&2; exit 1; }

echo "== 1. venv $SIM/venv ($("$PY312" -V)) with the image's packages"
"$PY312" -m venv "$SIM/venv"
VPY=$SIM/venv/bin/python
"$VPY" -m pip install -q --upgrade pip setuptools wheel
# what the image is counted on for, at its versions where KINDS.md gives them (numpy 2.5.2), else at the
# versions tested here (.whl/image-pins.txt); pytest, which the image has, for the check's tests
{ cat .whl/image-pins.txt; echo pytest; } >"$SIM/image-reqs.txt"
"$VPY" -m pip install -q -r "$SIM/image-reqs.txt"
SP=$("$VPY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
mkdir -p "$SP/torch-2.11.0+cu130.dist-info"
printf 'Metadata-Version: 2.1\nName: torch\nVersion: 2.11.0+cu130\n' >"$SP/torch-2.11.0+cu130.dist-info/METADATA"
echo pip >"$SP/torch-2.11.0+cu130.dist-info/INSTALLER"
: >"$SP/torch-2.11.0+cu130.dist-info/RECORD"
"$VPY" -m pip list --format=freeze >"$SIM/image-freeze.txt"
echo "$(wc -l <"$SIM/image-freeze.txt") distributions: $(tr '\n' ' ' <"$SIM/image-freeze.txt")"

echo "== 2. gpu_check.sh --install-only"
OUT=$SIM/out PYTHON=$VPY SITE=$SIM/site bash benchmark/gpu_check.sh --install-only


echo "== 3. offline resolution against .whl (moviepy: an empty stand-in wheel)"
mkdir -p "$SIM/stub"
"$VPY" - "$SIM/stub" <<'EOF'
import sys, zipfile
with zipfile.ZipFile(f"{sys.argv[1]}/moviepy-2.2.1-py3-none-any.whl", "w") as whl:
    whl.writestr("moviepy-2.2.1.dist-info/METADATA", "Metadata-Version: 2.1\nName: moviepy\nVersion: 2.2.1\n")
    whl.writestr("moviepy-2.2.1.dist-info/WHEEL", "Wheel-Version: 1.0\nRoot-Is-Purelib: true\nTag: py3-none-any\n")
    whl.writestr("moviepy-2.2.1.dist-info/RECORD", "")
EOF
# staq_sb3 itself, without PYTHONPATH (the venv as the image leaves it): pip resolves every requirement
# from the installed packages (torch: the faked 2.11.0+cu130) and .whl, and reaches no index
PYTHONPATH= "$VPY" -m pip install --dry-run --no-index --find-links .whl --find-links "$SIM/stub" \
    --no-build-isolation . 2>&1 | tee "$SIM/resolve.log" | grep -v "^  " | tail -3
grep -q "^Would install" "$SIM/resolve.log"

echo "== 4. the carried packages that need no torch, from $SIM/site"
PYTHONPATH=$PWD:$SIM/site "$VPY" - <<'EOF'
import gymnasium as gym, mujoco, optuna, huggingface_hub, pygame, Box2D, minatar  # noqa: F401
import minatar.gym
minatar.gym.register_envs()
for env_id in ["Hopper-v4", "LunarLander-v3", "MinAtar/Breakout-v1"]:
    env = gym.make(env_id)
    env.reset(seed=0)
    print(env_id, env.step(env.action_space.sample())[1])
optuna.logging.set_verbosity(optuna.logging.WARNING)
study = optuna.create_study(storage=f"sqlite:////tmp/staq-gpu-sim/optuna.db", study_name="check")
study.optimize(lambda t: t.suggest_float("x", -1, 1) ** 2, n_trials=3)
print("optuna", optuna.__version__, "sqlite study:", len(study.trials), "trials; mujoco", mujoco.__version__,
      "huggingface_hub", huggingface_hub.__version__, "from", huggingface_hub.__file__)
EOF
echo "all four parts passed"
