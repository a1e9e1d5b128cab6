#!/usr/bin/env bash
# Make the GPU figures of docs/benchmarks.md, docs/reproduction and docs/gns-mix2d.
#
#   scripts/gpu-figures.sh [SECTION ...]      (default: all sections, in this order)
#
# Sections: tests bench cache grad table reproduce batch datagen gen-sweep mix2d-full gns-data
# gns-train gns-eval (mix2d-full: the whole mix2d recipe with the generator's defaults;
# batch: scripts/bench_batch.py, batched scenes with graph and eager solves vs one at a
# time, BATCH_SIZES; gen-sweep: the generator's throughput on GEN_N mix2d trajectories for
# each of GEN_CONFIGS, "WORKERSxBATCH", graph solves with a trailing g, else eager)
# Environment: OUT (logs and results; default out/gpu-figures), DEVICE (default cuda:0),
# BUDGET (seconds for the whole call; sections are cut to what is left, default 3600),
# PYTHON (default python3), GNS_DATA (default $OUT/mix2d-subset), GNS_SPLITS
# (default "train=96 valid=8 test=8"), GNS_SET (more overrides), GNS_GEN (generator options;
# default: the generator's own, 4 workers x 32 scenes per GPU), GNS_HEADS
# (default "node flux"), BENCH_TRAJECTORIES (test scenes of the learned-vs-physical bench,
# default 4), TRAIN_MINUTES (default 15), GEN_CONFIGS and GEN_N (gen-sweep), MPS=1 (start
# the CUDA MPS daemon before the multi-worker datagen runs, if nvidia-cuda-mps-control
# exists).
# Run from the project root with torchmix importable (pip install -e ., or PYTHONPATH).
set -u
OUT=${OUT:-out/gpu-figures}
DEVICE=${DEVICE:-cuda:0}
BUDGET=${BUDGET:-3600}
PY=${PYTHON:-python3}
GNS_DATA=${GNS_DATA:-$OUT/mix2d-subset}
GNS_SPLITS=${GNS_SPLITS:-"train=96 valid=8 test=8"}
TRAIN_MINUTES=${TRAIN_MINUTES:-15}
export PYTHONUNBUFFERED=1 TQDM_MININTERVAL=20
mkdir -p "$OUT"
T0=$(date +%s)
left() { echo $(( BUDGET - ($(date +%s) - T0) )); }

# step MAX_SECONDS cmd...: run cmd, bounded by MAX_SECONDS and the budget left
step() {
  local m=$1; shift
  local l; l=$(left)
  local t=$(( m < l ? m : l ))
  if [ "$t" -le 5 ]; then echo "### SKIP (no time left): $*"; return 0; fi
  echo "### $(date +%T) [+$(( $(date +%s) - T0 ))s, limit ${t}s] $*"
  timeout -s INT -k 15 "$t" "$@"
  echo "### rc=$? after +$(( $(date +%s) - T0 ))s"
}

# the GNS subset's overrides: splits, plus GNS_SET ("simulation.frames=12 ..." for a dry run)
splits() {
  local a=() kv
  for kv in $GNS_SPLITS; do a+=(--set "splits.$kv"); done
  for kv in ${GNS_SET:-}; do a+=(--set "$kv"); done
  echo "${a[@]}"
}

sec_tests() { step 300 $PY -m pytest -m cuda -q -p no:cacheprovider tests -rA; }

# the paper's 203k-particle dam break against its GTX 1080 figure, and the long
# conservation run (with one 3D 100k row of the size table)
sec_bench() {
  step 240 $PY -m torchmix.bench --device "$DEVICE" --dims 3 --sizes 100000 --paper \
    --conservation 10000 --conservation-n 2000
}

# the launch replay of torchmix.ops off, then on: small scenes, where launches dominate
sec_cache() {
  step 90 env TORCHMIX_LAUNCH_CACHE=0 $PY -m torchmix.bench --device "$DEVICE" --dims 2 \
    --sizes 10000 --warmup 100 --steps 300
  step 90 $PY -m torchmix.bench --device "$DEVICE" --dims 2 --sizes 10000 --warmup 100 \
    --steps 300
}

# the whole size table (10k-2M, 2D and 3D), and with DFSPH warm start
sec_table() {
  step 300 $PY -m torchmix.bench --device "$DEVICE"
  step 200 $PY -m torchmix.bench --device "$DEVICE" --dims 2 3 --sizes 10000 100000 \
    --warm-start
}

sec_grad() { step 200 $PY -m torchmix.bench --device "$DEVICE" --dims 2 --sizes 10000 --grad; }

sec_reproduce() { step 400 $PY -m torchmix.reproduce --device "$DEVICE" --out "$OUT/reproduction"; }

# the batched solver against one scene at a time, at mix2d's spacing (~1.6k particles)
sec_batch() {
  # shellcheck disable=SC2086
  step 150 $PY scripts/bench_batch.py --device "$DEVICE" --spacing 0.01 --steps 100 \
    --sizes ${BATCH_SIZES:-1 8 32 128}
  # the generator's own draws (bodies, pouring, ~100 pressure iterations per step)
  step 200 $PY scripts/bench_batch.py --device "$DEVICE" --recipe mix2d --steps 30 --sizes 16 64
}

sec_gen-sweep() {
  local cfg w b g
  for cfg in ${GEN_CONFIGS:-4x32 4x32g 8x16g 2x64g}; do
    g=0; case $cfg in *g) g=1; cfg=${cfg%g};; esac
    w=${cfg%x*}; b=${cfg#*x}
    step 400 env TORCHMIX_GRAPHS=$g $PY -m datagen mix2d --out "$OUT/sweep-$cfg-g$g" \
      --device "$DEVICE" --workers "$w" --batch "$b" --no-previews \
      --set splits.train=${GEN_N:-128} --set splits.valid=0 --set splits.test=0
  done
}

# the whole mix2d recipe with the generator's defaults (4 workers x 32 scenes per GPU);
# a call cut by BUDGET is resumed by running the section again (add the calls' times)
sec_mix2d-full() {
  step 1800 $PY -m datagen mix2d --out "$OUT/mix2d-full" --device "$DEVICE" --no-previews
  $PY -m torchmix.io validate "$OUT/mix2d-full" | tail -1
}

sec_datagen() {
  # concurrent workers, unbatched: 1 and 8 processes on the GPU
  step 120 $PY -m datagen mix2d --out "$OUT/mix2d-w1" --device "$DEVICE" --workers 1 --batch 1 \
    --no-previews --set splits.train=2 --set splits.valid=0 --set splits.test=0
  step 180 $PY -m datagen mix2d --out "$OUT/mix2d-w8" --device "$DEVICE" --workers 8 --batch 1 \
    --no-previews --set splits.train=16 --set splits.valid=0 --set splits.test=0
  if [ "${MPS:-0}" = 1 ] && command -v nvidia-cuda-mps-control >/dev/null; then
    nvidia-cuda-mps-control -d && echo "### MPS daemon started"
    step 150 $PY -m datagen mix2d --out "$OUT/mix2d-w8-mps" --device "$DEVICE" --workers 8 --batch 1 \
      --no-previews --set splits.train=16 --set splits.valid=0 --set splits.test=0
    echo quit | nvidia-cuda-mps-control
  fi
  step 150 $PY -m datagen mix3d --out "$OUT/mix3d-w8" --device "$DEVICE" --workers 8 --batch 1 \
    --no-previews --set splits.train=8 --set splits.valid=0 --set splits.test=0
}

# the GNS subset, made by the batched generator (GNS_GEN; default the generator's GPU
# default, 4 workers x 32 scenes): it is also the batched generator's throughput figure.
# If that fails, the rest is made one scene per worker (the run resumes).
sec_gns-data() {
  # shellcheck disable=SC2046,SC2086
  step 1800 $PY -m datagen mix2d --out "$GNS_DATA" --device "$DEVICE" ${GNS_GEN:-} $(splits)
  if ! $PY -m torchmix.io validate "$GNS_DATA" >/dev/null 2>&1; then
    # shellcheck disable=SC2046
    step 1800 $PY -m datagen mix2d --out "$GNS_DATA" --device "$DEVICE" --workers 8 --batch 1 $(splits)
  fi
  $PY -m torchmix.io validate "$GNS_DATA" | tail -3
}

sec_gns-train() {
  local head
  for head in ${GNS_HEADS:-node flux}; do  # side by side on one GPU; --resume continues a cut run
    step $(awk "BEGIN{print int(60 * $TRAIN_MINUTES + 300)}") $PY -m models train --data "$GNS_DATA" \
      --out "$OUT/gns-$head" --device "$DEVICE" --minutes "$TRAIN_MINUTES" --resume \
      --phase-head $head --batch-size 4 --lr 3e-4 --lr-final 1e-6 --lr-decay-steps 50000 \
      --val-every 1000 --ckpt-every 1000 --log-every 100 --workers 3 --no-progress \
      > "$OUT/train-$head.log" 2>&1 &
  done
  wait
  for head in ${GNS_HEADS:-node flux}; do echo "== $head"; tail -3 "$OUT/gns-$head/log.csv"; done
}

sec_gns-eval() {
  local head ck
  for head in ${GNS_HEADS:-node flux}; do
    ck=$OUT/gns-$head/best.pt; [ -f "$ck" ] || ck=$OUT/gns-$head/last.pt
    step 200 $PY -m models evaluate --ckpt "$ck" --data "$GNS_DATA" \
      --out "$OUT/gns-$head/evaluate" --device "$DEVICE" --render 2
  done
  ck=$OUT/gns-node/best.pt; [ -f "$ck" ] || ck=$OUT/gns-node/last.pt
  step 400 $PY -m models bench --ckpt "$ck" --data "$GNS_DATA" --out "$OUT/bench-learned" \
    --device "$DEVICE" --trajectories "${BENCH_TRAJECTORIES:-4}"
}

ALL="tests bench cache grad table reproduce batch datagen gen-sweep mix2d-full gns-data gns-train gns-eval"
[ "${1:-}" = "-h" ] || [ "${1:-}" = "--help" ] && { awk 'NR > 1 && !/^#/ {exit} NR > 1' "$0"; exit 0; }
nvidia-smi -L 2>/dev/null
for s in ${@:-$ALL}; do
  case " $ALL " in *" $s "*) ;; *) echo "unknown section $s (one of: $ALL)"; exit 2;; esac
  "sec_$s" 2>&1 | tee "$OUT/$s.log"
done
