#!/usr/bin/env bash
# The GPU measurements of issue 19 in one call (under 10 minutes on an H100), every number beside
# the device's name:
#   1. MVSRECON_TEST_DEVICE=cuda pytest tests/test_parity.py (fp32 parity; bf16/fp16 within their bounds)
#   2. bench/model_forward.py at 1152x1536 (HxW), 4/10/20 sources, both variants: streaming in every
#      precision, caching in the default one (auto = fp16 on CUDA)
#   3. bench/infer.py on a 20-view rendered scene at 1536x1152 (WxH; rendered at half size and
#      enlarged as it loads), 10 sources: GPU busy share (CUDA events), fp16 / bf16 depth against fp32
#   4. bench/model_forward.py at 2048x3072 (6.3 MP) with 10 sources, both variants
#   5. the largest 4:5 size that fits the free GPU memory with 10 sources (fit, then run)
# Each step has its own time limit inside one overall deadline, so a slow step costs only itself.
#
#   bash bench/gpu_check.sh                 # on the GPU machine, from anywhere in the repository
#   SMOKE=1 bash bench/gpu_check.sh         # the same commands on the CPU at toy sizes (checks the script)
#
# Output: stdout, and a copy in $OUT/gpu_check.log (default /tmp/gpu_check; set OUT to keep it).
set -u
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
PY=${PYTHON:-python3}
OUT=${OUT:-/tmp/gpu_check}
mkdir -p "$OUT"
LOG="$OUT/gpu_check.log"
: > "$LOG"
START=$(date +%s)

if [ "${SMOKE:-0}" = 1 ]; then
  DEV=cpu; DEADLINE=${DEADLINE:-3000}; SLOW=6  # bf16 and fp16 are emulated on most CPUs: x10 slower
  HW=64x80; SRC="1 2"; BIG=128x128; FIT_SIZES="64x64 128x128"; FIT_BUDGET=0.45
  SCENE=(--size 96x64 --upsample 2 --views 4 --view-counts 4 --sources 2); THREADS=2
  PARITY=(-k "dino and bf16")
else
  DEV=cuda; DEADLINE=${DEADLINE:-560}; SLOW=1
  HW=1152x1536; SRC="4 10 20"; BIG=2048x3072; FIT_SIZES="1024x1280 2048x2560"; FIT_BUDGET=free
  SCENE=(--size 1536x1152 --upsample 2 --views 20 --view-counts 20 --sources 10); THREADS=8
  PARITY=()
fi

say() { echo "$*" | tee -a "$LOG"; }
# step LIMIT_S TITLE CMD...: run CMD with min(LIMIT_S, time left) seconds, output to stdout and the log
step() {
  local limit=$(( $1 * SLOW )) title=$2 left
  shift 2
  left=$(( DEADLINE - ($(date +%s) - START) ))
  [ "$limit" -gt "$left" ] && limit=$left
  say ""
  say "=== $title  [$(date +%T), ${limit}s allowed, $(( $(date +%s) - START ))s elapsed]"
  if [ "$limit" -le 5 ]; then say "skipped: no time left"; return; fi
  timeout --signal=INT --kill-after=10 "$limit" "$@" 2>&1 | tee -a "$LOG"
  local rc=${PIPESTATUS[0]}
  [ "$rc" = 0 ] || say "exit status $rc$([ "$rc" = 124 ] && echo ' (time limit)')"
}

step 20 "device" $PY -c "
import platform, torch
print('torch', torch.__version__, 'python', platform.python_version())
if torch.cuda.is_available():
    for i in range(torch.cuda.device_count()):
        p = torch.cuda.get_device_properties(i)
        print(f'cuda:{i}', p.name, f'{p.total_memory / 2**30:.1f} GiB', 'capability', f'{p.major}.{p.minor}')
else:
    print('no CUDA device: numbers below are the CPU')
"

step 150 "1. parity on $DEV" env MVSRECON_TEST_DEVICE=$DEV $PY -m pytest -q -p no:cacheprovider \
  tests/test_parity.py "${PARITY[@]}"

step 200 "2. model_forward $HW on $DEV" $PY bench/model_forward.py --device $DEV --one-process \
  --sizes $HW --sources $SRC --policies recompute --precisions fp32 bf16 fp16 --warmup 1 --repeats 2
step 60 "2b. model_forward $HW on $DEV, cached source features" $PY bench/model_forward.py --device $DEV \
  --one-process --sizes $HW --sources $SRC --policies cache --precisions fp16 --warmup 1 --repeats 2

step 150 "3. infer on a rendered scene ($DEV): GPU busy share, precision errors" $PY bench/infer.py \
  --estimator mvsformer --device $DEV "${SCENE[@]}" --precisions fp32 fp16 bf16 --threads $THREADS \
  --work "$OUT/infer" --json "$OUT/infer.json"

step 60 "4. model_forward $BIG, 10 sources on $DEV" $PY bench/model_forward.py --device $DEV --one-process \
  --sizes $BIG --sources 10 --policies recompute --precisions fp32 fp16 --warmup 1 --repeats 1

step 150 "5. largest 4:5 size for 10 sources on $DEV ($FIT_BUDGET)" $PY bench/model_forward.py --device $DEV \
  --variants mvsformer --sources 10 --policies recompute --precisions fp16 --fit-memory $FIT_BUDGET \
  --fit-sizes $FIT_SIZES --fit-verify --warmup 0 --repeats 1

say ""
say "=== done in $(( $(date +%s) - START ))s; log: $LOG"
