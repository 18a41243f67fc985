#!/usr/bin/env bash
# The project on a GPU, end to end, in under 8 minutes, its figures in ONE file:
#
#   benchmarks/gpu_check.sh [--device cuda|cpu] [--out DIR] [--overwrite]
#
#   --device cuda (default)  the real check, sized for one GPU (budgets below)
#   --device cpu             a dry run: the same stages with tiny budgets (tests run it)
#   --out DIR                default runs/gpu-check; the figures go to DIR/gpu_check.md
#
# Stages (each the project's own command, on the recorded sample in recordings/sample):
#   1. invaders train a2c / gail / discriminator with --device DEVICE, briefly
#   2. invaders evaluate of three rows (A2C, GAIL, the eq. 5.1 hybrid at lambda 1) on DEVICE,
#      and the same weights and seeds evaluated again on the CPU
#   3. gpu_check.py compare: do the two tables match (see its docstring for what "match" means)
#   4. gpu_check.py speed: A2C and GAIL agent steps/s on DEVICE against the CPU, one process
# Exit status: 0 when every stage ran and the tables match, 1 on a mismatch, 2 on bad input.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEVICE=cuda
OUT="$ROOT/runs/gpu-check"
OVERWRITE=0
while [ $# -gt 0 ]; do
  case "$1" in
    --device) DEVICE="${2:-}"; shift 2 ;;
    --out) OUT="${2:-}"; shift 2 ;;
    --overwrite) OVERWRITE=1; shift ;;
    -h|--help) sed -n '2,17p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "gpu_check.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

case "$DEVICE" in
  cuda)  # sized for one GPU: about 5 minutes on 16 cores
    A2C_STEPS=20000; GAIL_STEPS=9600; DISC_ITERS=300; VAL_PAIRS=240; EPISODES=4; EVAL_ENVS=4
    SPEED_STEPS=10000; SPEED_ENVS="4 16" ;;
  cpu)   # the dry run: tiny budgets that prove every stage
    A2C_STEPS=800; GAIL_STEPS=480; DISC_ITERS=20; VAL_PAIRS=32; EPISODES=2; EVAL_ENVS=2
    SPEED_STEPS=480; SPEED_ENVS="4" ;;
  *) echo "gpu_check.sh: --device must be cuda or cpu, not '$DEVICE'" >&2; exit 2 ;;
esac

MD="$OUT/gpu_check.md"
if [ -e "$OUT" ] && [ -n "$(ls -A "$OUT" 2>/dev/null)" ]; then
  if [ "$OVERWRITE" != 1 ]; then
    echo "gpu_check.sh: $OUT is not empty; pass --overwrite to replace an earlier check there" >&2
    exit 2
  fi
  if [ ! -f "$MD" ]; then  # never remove a folder that is not an earlier check
    echo "gpu_check.sh: $OUT holds no gpu_check.md, so it is not an earlier check; choose another --out" >&2
    exit 2
  fi
  rm -rf -- "$OUT"
fi
mkdir -p "$OUT"

PY="${PYTHON:-python3}"
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"
SAMPLE="$ROOT/recordings/sample"
LOG="$OUT/log.txt"
START=$SECONDS

if [ "$DEVICE" = cuda ] && ! "$PY" -c "import torch, sys; sys.exit(not torch.cuda.is_available())"; then
  echo "gpu_check.sh: torch sees no CUDA GPU here; run it on a GPU machine, or --device cpu for the dry run" >&2
  exit 2
fi

{
  echo "# GPU check (\`benchmarks/gpu_check.sh --device $DEVICE\`)"
  echo
  [ "$DEVICE" = cpu ] && echo "**Dry run on the CPU**: tiny budgets; every \"device\" figure is the CPU's." && echo
  echo "Started $(date -u '+%Y-%m-%d %H:%M UTC') on $(hostname); $(nproc) CPU cores; commit $(git -C "$ROOT" rev-parse --short HEAD 2>/dev/null || echo unknown)."
  "$PY" -c "import torch; print(f'torch {torch.__version__}, CUDA {torch.version.cuda}, cuDNN {torch.backends.cudnn.version()}; ' + (f'GPU {torch.cuda.get_device_name(0)}' if torch.cuda.is_available() else 'no GPU'))"
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | sed 's/^/nvidia-smi: /'
  echo
  echo "## Stages"
  echo
  echo "| stage | command | wall s |"
  echo "|---|---|---|"
} >"$MD"

# The sample's environment, so that the A2C agent trains, plays and is compared in its MDP.
read -r STICKY MAX_FRAMES < <("$PY" - "$SAMPLE" <<'PY'
import sys
from collector.recording import Recording, find_recordings
with Recording(find_recordings(sys.argv[1])[0][0]) as rec:
    c = rec.env_config
print(c.repeat_action_probability, c.max_episode_frames)
PY
)

stage() {  # stage NAME ARGS...: run `invaders ARGS` (device or CPU), note its wall time
  local name="$1"; shift
  local t0=$SECONDS
  echo "[$name] invaders $*" | tee -a "$LOG"
  if ! "$PY" -m invaders "$@" >>"$LOG" 2>&1; then
    echo "| $name | \`invaders $*\` | FAILED |" >>"$MD"
    echo "gpu_check.sh: stage $name failed; its output is in $LOG" >&2
    tail -n 20 "$LOG" >&2
    exit 1
  fi
  echo "| $name | \`invaders $*\` | $((SECONDS - t0)) |" >>"$MD"
}

stage train-a2c train a2c --out "$OUT/a2c" --steps "$A2C_STEPS" --num-envs 4 --num-steps 20 \
  --sticky "$STICKY" --max-frames "$MAX_FRAMES" --device "$DEVICE"
stage train-gail train gail --data "$SAMPLE" --out "$OUT/gail" --steps "$GAIL_STEPS" \
  --num-envs 4 --num-steps 20 --g-steps 3 --d-steps 1 --device "$DEVICE"
stage train-disc train discriminator --data "$SAMPLE" --agent "$OUT/a2c" --out "$OUT/disc" \
  --iterations "$DISC_ITERS" --batch-size 240 --val-every 10 --val-pairs "$VAL_PAIRS" \
  --val-agent-pairs "$VAL_PAIRS" --save-every 100 --device "$DEVICE"
EVAL=(evaluate --data "$SAMPLE" --agent "$OUT/a2c" --agent "$OUT/gail" --hybrid "$OUT/a2c" "$OUT/disc"
  --lambdas 1 --episodes "$EPISODES" --envs "$EVAL_ENVS" --seed 0)
stage evaluate-device "${EVAL[@]}" --out "$OUT/eval-$DEVICE" --device "$DEVICE"
if [ "$DEVICE" = cpu ]; then CPU_EVAL="$OUT/eval-cpu-again"; else CPU_EVAL="$OUT/eval-cpu"; fi
stage evaluate-cpu "${EVAL[@]}" --out "$CPU_EVAL" --device cpu
echo >>"$MD"

STATUS=0
if ! "$PY" "$ROOT/benchmarks/gpu_check.py" compare "$OUT/eval-$DEVICE" "$CPU_EVAL" \
  --device "$DEVICE" --md "$MD" 2>&1 | tee -a "$LOG"; then
  STATUS=1
fi
# shellcheck disable=SC2086  # SPEED_ENVS is a list of numbers
"$PY" "$ROOT/benchmarks/gpu_check.py" speed --device "$DEVICE" --steps "$SPEED_STEPS" \
  --envs $SPEED_ENVS --md "$MD" 2>&1 | tee -a "$LOG"

ELAPSED=$((SECONDS - START))
{
  echo "## Total"
  echo
  echo "$ELAPSED s in all (the GPU budget is 8 minutes: $([ $ELAPSED -le 480 ] && echo within it || echo OVER it))."
  [ $STATUS = 0 ] && echo "Tables: MATCH." || echo "Tables: MISMATCH (see above)."
} >>"$MD"
echo "wrote $MD ($ELAPSED s)"
exit $STATUS
