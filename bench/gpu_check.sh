#!/usr/bin/env bash
# The GPU path in one short run (at most 8 minutes: every part has its own time limit).
#
#     make setup && bash bench/gpu_check.sh        # from the repository root
#
# Prints the GPU's name, then
#   1. pretraining tokens/s of the full craft training step (paper sizes, batch 10, context 500)
#      on the CPU and on the GPU (bf16 autocast, fused attention), with the GPU's peak memory
#      at context 5,000 (bench/pretrain_throughput.py);
#   2. the belief's incremental step on the GPU at contexts 2, 1,000 and 5,000, batch 4 and 10,
#      bf16 and float32 cache, with and without CUDA graphs, beside the floor of reading its
#      cache, and its largest difference from a float32 infer (bench/belief_step.py);
#   3. finetune frames/s, `craft finetune --belief craft --belief-mode scratch` (online ELBO
#      updates, the paper's setting), 10 environments x 1 episode of 500 steps per update, two
#      updates, on the CPU and on the GPU (from each run's metrics.jsonl: the last update).
# Without a GPU the CPU parts run, the GPU parts are skipped with a message, and it exits 0 (1
# if nvidia-smi sees a GPU that torch cannot use: a CPU-only torch, or a driver mismatch).
# Paste everything it prints, card name included, into the report.
set -u
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
CRAFT=${CRAFT:-.venv/bin/craft}
if [ ! -x "$PY" ]; then
  echo "error: $PY not found: run 'make setup' first (or set PY=...)" >&2
  exit 2
fi
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
START=$SECONDS

# run LIMIT_S CMD...: the command, cut off after LIMIT_S seconds with a message
run() {
  local limit=$1
  shift
  timeout --kill-after=10 "$limit" "$@"
  local rc=$?
  if [ $rc -eq 124 ] || [ $rc -eq 137 ]; then
    echo "  (stopped: over its time limit of ${limit} s)"
  elif [ $rc -ne 0 ]; then
    echo "  (failed with exit code $rc)"
  fi
}

# finetune_rate DEVICE LIMIT_S: two short updates of craft finetune; its last update's rates
finetune_rate() {
  local device=$1 out="$TMP/finetune-$1"
  timeout --kill-after=10 "$2" "$CRAFT" finetune --out "$out" --device "$device" \
    --belief craft --belief-mode scratch --benchmark ML10 --frames 10000 --num-envs 10 \
    --episodes-per-meta 1 --max-steps 500 --workers "$WORKERS" --checkpoint-every 2 --quiet \
    >"$TMP/finetune-$device.log" 2>&1
  local rc=$?
  if [ $rc -eq 124 ] || [ $rc -eq 137 ]; then
    echo "  (finetune on $device stopped: over its time limit of $2 s)"
  elif [ $rc -ne 0 ]; then
    echo "  (finetune on $device failed with exit code $rc:)"
    tail -5 "$TMP/finetune-$device.log"
  fi
  "$PY" - "$out/metrics.jsonl" "$device" <<'EOF'
import json, sys
from pathlib import Path
path, device = Path(sys.argv[1]), sys.argv[2]
lines = [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []
if not lines:
    print(f"  finetune on {device}: no update finished (see above)")
else:
    r = lines[-1]
    print(f"  finetune on {device}: {r['sps']:8,.0f} frames/s  (rollout {r['rollout_sps']:,.0f} "
          f"frames/s; per update: rollout {r['rollout_s']:.1f} s, ELBO {r['elbo_s']:.1f} s, "
          f"PPO {r['ppo_s']:.1f} s; update {r['step']} of {r['frames']:,} frames)")
EOF
}

WORKERS=$(( $(nproc) < 8 ? $(nproc) : 8 ))
echo "== gpu_check: $(date -u '+%Y-%m-%d %H:%M UTC'), $(nproc) CPU cores"
"$PY" -c "import torch; print('torch', torch.__version__, '| CUDA build', torch.version.cuda)"
GPU=$("$PY" -c "import torch; print(torch.cuda.get_device_name(0) if torch.cuda.is_available() else '')" 2>/dev/null)
SMI=""
if command -v nvidia-smi >/dev/null 2>&1; then
  SMI=$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null)
fi
if [ -n "$GPU" ]; then
  echo "GPU: $GPU${SMI:+ (nvidia-smi: $SMI)}"
else
  echo "GPU: none visible to torch: the GPU parts below are skipped, the CPU parts run"
  [ -n "$SMI" ] && echo "  but nvidia-smi sees: $SMI (a CPU-only torch, or a driver mismatch?)"
fi

echo
echo "== 1. pretraining tokens/s (craft, d 256, batch 10, context 500)"
echo "-- CPU"
run 75 "$PY" bench/pretrain_throughput.py --device cpu --steps 2 --rounds 1 --no-memory
if [ -n "$GPU" ]; then
  echo "-- GPU"
  run 75 "$PY" bench/pretrain_throughput.py --device cuda --steps 10 --rounds 3
fi

echo
echo "== 2. belief step on the GPU (craft, contexts 2 to 5,000; CUDA graphs on and off)"
if [ -n "$GPU" ]; then
  run 120 "$PY" bench/belief_step.py --device cuda --contexts 2 1000 5000 --batch 4 10 \
    --kv-dtype bfloat16 float32 --step-graphs auto off --check-len 600
else
  echo "  skipped: no GPU"
fi

echo
echo "== 3. finetune frames/s (craft scratch: online ELBO; $WORKERS env processes)"
finetune_rate cpu 150
if [ -n "$GPU" ]; then
  finetune_rate cuda 90
fi

echo
echo "== gpu_check done in $(( SECONDS - START )) s"
if [ -z "$GPU" ]; then
  echo "NO GPU: only the CPU parts ran. Run this on a machine with a CUDA GPU for the GPU figures."
  [ -n "$SMI" ] && exit 1
fi
exit 0
