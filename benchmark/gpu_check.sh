#!/usr/bin/env bash
# StaQ's GPU check as one command, for a bare offline GPU machine (the device tool's `run`, with the wheels
# of benchmark/gpu_wheels.py carried in .whl) or any CUDA machine where the package is installed:
#
#   bash benchmark/gpu_check.sh [--rehearse] [--install-only] [--dry-run]
#
# Every step runs under its own timeout whatever the earlier ones did; $OUT/summary.txt lists each step's
# exit status (0 passed, 124 timed out, "skip" not run) and seconds, after the machine's description:
#   install           .whl/*.whl into $SITE (pip --no-index --no-deps: the machine's torch stays), put on
#                     PYTHONPATH after the worktree; skipped without .whl (the packages are installed already)
#   package           pip install --no-index --no-build-isolation --no-deps -e .
#   pip-check         python -m benchmark.gpu_wheels --audit: every requirement of staq_sb3 and of the carried
#                     packages met (extras included), and what `pip check` says of them
#   imports           every package StaQ uses, one step of each kind of environment, the CUDA device
#   learn             StaQ on CartPole-v1, 3000 steps on the GPU: steps/s and where the stack lives
#   tests             the CUDA tests: stack, buffer cache, StaQ, kernels, and conv stacks where they exist
#   throughput        python -m benchmark.throughput --device cuda --only gpu acting update conv (conv stacks)
#   throughput-learn  python -m benchmark.throughput --device cuda --only learn
# Files under $OUT (7 of the 8 the device tool returns): summary.txt, gpu-check.log (all steps' output),
# gpu-tests.log, throughput-gpu.{md,json}, throughput-gpu-learn.{md,json}. Commit them under
# benchmark/results/ (they name the device). The timeouts add up to 570 s (the device call: timeout_s
# 600); 4-5 minutes is the estimate for an H100, not yet measured.
#   --rehearse      the same steps on the CPU, shorter (checks this script where no GPU is); skips `package`
#                   (it would install into the Python in use)
#   --install-only  install, package and pip-check only (benchmark/gpu_wheels_check.sh uses it)
#   --dry-run       print each step's command, run nothing
# Environment: OUT (default benchmark/results/gpu-check), PYTHON (default python3), SITE (default
# /tmp/staq-gpu-site), WHEELS (default .whl).
set -u
cd "$(dirname "$0")/.." || exit 1
ROOT=$PWD
MODE=cuda INSTALL_ONLY=0 DRY=0
for arg in "$@"; do
    case $arg in
        --rehearse) MODE=cpu ;;
        --install-only) INSTALL_ONLY=1 ;;
        --dry-run) DRY=1 ;;
        *) echo "argument=$arg is invalid: --rehearse, --install-only or --dry-run" >&2; exit 2 ;;
    esac
done
OUT=${OUT:-benchmark/results/gpu-check}
PY=${PYTHON:-python3}
SITE=${SITE:-/tmp/staq-gpu-site}
WHEELS=${WHEELS:-.whl}
if [ "$DRY" = 0 ]; then
    mkdir -p "$OUT" && OUT=$(cd "$OUT" && pwd) || exit 1
fi
LOG=$OUT/gpu-check.log SUMMARY=$OUT/summary.txt
export PYTHONUNBUFFERED=1 CUBLAS_WORKSPACE_CONFIG=:4096:8
export PYTHONPATH=$ROOT:$SITE${PYTHONPATH:+:$PYTHONPATH}
FAILED=0

# step NAME TIMEOUT_S COMMAND...: run it (output to the log, the terminal and $STEP_LOG if set), record its status
step() {
    local name=$1 limit=$2 start rc
    shift 2
    if [ "$DRY" = 1 ]; then
        printf '%-17s %4ss  %s\n' "$name" "$limit" "$*"
        return 0
    fi
    echo "=== $name (timeout ${limit}s): $*" | tee -a "$LOG"
    start=$(date +%s)
    timeout --kill-after=10 "$limit" "$@" 2>&1 | tee -a "$LOG" ${STEP_LOG:+"$STEP_LOG"}
    rc=${PIPESTATUS[0]}
    printf '%-17s rc=%-4s %4ss\n' "$name" "$rc" "$(($(date +%s) - start))" | tee -a "$SUMMARY" "$LOG"
    [ "$rc" = 0 ] || FAILED=1
}
skip() {
    [ "$DRY" = 1 ] && { printf '%-17s skip   %s\n' "$1" "$2"; return 0; }
    printf '%-17s rc=skip (%s)\n' "$1" "$2" | tee -a "$SUMMARY" "$LOG"
}

[ "$DRY" = 0 ] && {
    : >"$LOG"
    : >"$OUT/gpu-tests.log"
    echo "StaQ GPU check, mode $MODE, $(date -u +%FT%TZ), commit $(git rev-parse --short HEAD 2>/dev/null || echo '?')"
    command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
    "$PY" -c 'import platform, sys; print("python", sys.version.split()[0], sys.executable, platform.machine())'
    "$PY" -c 'import torch as th; print("torch", th.__version__, "cuda", th.version.cuda, "available", th.cuda.is_available(),
        th.cuda.get_device_name(0) if th.cuda.is_available() else "")' 2>&1 | tail -1
    echo "step              status  seconds"
} >"$SUMMARY" 2>&1 && cat "$SUMMARY"

# -- installation -------------------------------------------------------------------------------------
if compgen -G "$WHEELS/*.whl" >/dev/null; then
    step install 40 "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
        --target "$SITE" "$WHEELS"/*.whl
else
    skip install "no $WHEELS/*.whl"
fi
if [ "$MODE" = cpu ] && [ "$INSTALL_ONLY" = 0 ]; then
    skip package "rehearsal: would install into $PY"
elif ! compgen -G "$WHEELS/*.whl" >/dev/null && "$PY" -c 'import importlib.metadata as m; m.version("staq_sb3")' 2>/dev/null; then
    skip package "staq_sb3 is installed"
else
    step package 30 "$PY" -m pip install -q --no-index --no-build-isolation --no-deps -e .
fi
step pip-check 20 "$PY" -m benchmark.gpu_wheels --audit "$SITE"
if [ "$INSTALL_ONLY" = 1 ]; then
    [ "$DRY" = 1 ] || { echo "overall: $([ $FAILED = 0 ] && echo passed || echo FAILED)" >>"$SUMMARY"; cat "$SUMMARY"; }
    exit $FAILED
fi

# -- the checks -------------------------------------------------------------------------------------
DEVICE=$MODE
step imports 30 "$PY" - "$DEVICE" <<'EOF'
import importlib, sys
import gymnasium as gym, torch as th
for name in ["staq_sb3", "staq_sb3.zoo", "stable_baselines3", "sb3_contrib", "rl_zoo3", "optuna", "gymnasium",
             "mujoco", "minatar", "Box2D", "huggingface_sb3", "huggingface_hub", "numpy", "pandas", "matplotlib"]:
    module = importlib.import_module(name)
    print(f"{name:18s} {getattr(module, '__version__', '-'):12s} {getattr(module, '__file__', '')}")
for env_id in ["CartPole-v1", "DiscreteHopper-v4", "LunarLander-v3", "MinAtar/Breakout-v1"]:
    env = gym.make(env_id)
    env.reset(seed=0)
    env.step(env.action_space.sample())
    print(f"{env_id}: observations {env.observation_space.shape}, {env.action_space}")
if sys.argv[1] == "cuda":
    assert th.cuda.is_available(), "torch sees no CUDA device"
    print("CUDA device:", th.cuda.get_device_name(0), th.cuda.get_device_properties(0))
EOF
LEARN_STEPS=3000
[ "$MODE" = cpu ] && LEARN_STEPS=1000
step learn 60 "$PY" - "$DEVICE" "$LEARN_STEPS" <<'EOF'
import sys, time
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from staq_sb3 import StaQ
device, steps = sys.argv[1], int(sys.argv[2])
model = StaQ("MlpPolicy", "CartPole-v1", learning_starts=500, policy_update_interval=500, device=device, seed=0)
print(f"learning {steps} steps on {model.device}", flush=True)
start = time.perf_counter()
model.learn(steps)
if model.device.type == "cuda":
    th.cuda.synchronize()
rate = steps / (time.perf_counter() - start)
ret, _ = evaluate_policy(model, model.get_env(), n_eval_episodes=5, deterministic=True)
where = model.actor.weight_0.device
print(f"learn: StaQ CartPole-v1, {steps} steps on {model.device} (stack on {where}, {len(model.actor)} networks): "
      f"{rate:.0f} steps/s; return {ret:.1f} (5 episodes)")
assert where.type == device, f"the stack is on {where}, asked {device}"
EOF
TESTS="tests/test_stacked.py tests/test_buffers.py tests/test_staq.py tests/test_kernels.py"
for extra in tests/test_policies.py tests/test_conv*.py; do [ -f "$extra" ] && TESTS="$TESTS $extra"; done
SELECT=()
[ "$MODE" = cpu ] && SELECT=(-k "cuda or device")                      # the rehearsal: a few tests
[ "$MODE" = cuda ] && "$PY" -c "import xdist" 2>/dev/null && SELECT=(-n 4)  # 16 cores there
# shellcheck disable=SC2086
STEP_LOG=$OUT/gpu-tests.log step tests 135 "$PY" -m pytest -q -p no:cacheprovider -rs "${SELECT[@]}" $TESTS
if [ "$MODE" = cpu ]; then
    step throughput 120 "$PY" -m benchmark.throughput --device cpu --quick --only update --out "$OUT/throughput-gpu.md"
    step throughput-learn 120 "$PY" -m benchmark.throughput --device cpu --quick --only memory \
        --out "$OUT/throughput-gpu-learn.md"
else
    step throughput 130 "$PY" -m benchmark.throughput --device cuda --threads 4 --only gpu acting update conv \
        --out "$OUT/throughput-gpu.md"
    step throughput-learn 125 "$PY" -m benchmark.throughput --device cuda --threads 4 --only learn \
        --out "$OUT/throughput-gpu-learn.md"
fi
[ "$DRY" = 1 ] && exit 0
echo "overall: $([ $FAILED = 0 ] && echo passed || echo FAILED)" >>"$SUMMARY"
ls -l "$OUT" >>"$LOG"
echo; cat "$SUMMARY"  # last, for whoever reads only the end of the output
exit $FAILED
