#!/usr/bin/env bash
# Rebuilds the shipped velocity models and the README's Table I from nothing but this repository:
#
#   training/reproduce.sh DATA_DIR            # simulate, export, train both frames, evaluate
#   STEP=eval training/reproduce.sh DATA_DIR  # only one step: simulate | export | train | eval
#
# DATA_DIR receives the simulated runs (about 9 GB), the exported windows (2 GB), the training
# folders and the evaluation JSON. Needs the training venv (training/README.md "Install") and a
# release build (`cargo build --release -p piggyback`). Set PIGGYBACK to use another binary,
# THREADS for torch's threads per training, MINUTES_HACF / MINUTES_HEADING for the budgets and
# EPOCHS_HACF / EPOCHS_HEADING to stop at a fixed epoch count instead (the model cards give the
# epoch counts of the shipped models: with those and the same thread count the runs repeat
# exactly). SCORE_RUNS=N (N > 0) also scores every SCORE_EVERY-th epoch's candidate by its
# integrated trajectory on the first N validation runs (RTE@1 m through PIGGYBACK eval), and
# SELECT_BY=trajectory exports the best of those instead of the lowest validation loss. RIO=1
# also trains RIO's network (GroupNorm, rotation-equivariance loss; MINUTES_RIO / EPOCHS_RIO)
# after the two, and the eval step adds its rows.
#
# The two trainings run side by side, one core each; on a 2-core machine this takes the
# budgets below (the shipped runs took 104 and 58 min; the script itself was not timed end
# to end). The seeds of every run follow from its split and index
# (tools/sim/README.md), so the simulated data is the same on every machine.
#
# The paper-size network (issue 29): DEVICE=auto (the default) trains on a GPU when torch sees
# one, and WIDTH then defaults to 1 (RoNIN's ResNet-18 1D, the paper's), else 0.25 on the CPU.
# WIDE=1 widens the training data beyond the lane runs: random-bounce runs at 100 Hz,
# diagonal-aisle stores at 200 Hz, turned docks and lane runs at 400 Hz, each through the
# resampler as a phone's would be (WIDE_RUNS per kind, 20; bounce twice that), and 4 bounce
# validation runs. ONLY="hacf" (or "heading", "hacf heading" the default) picks the trainings.
# TRAIN_RUNS / VAL_RUNS / EVAL_RUNS (320 / 16 / 12) and RUN_MINUTES (a length for every run;
# default: the simulator's) size the data, JOBS the simulator's parallel runs (default: every
# core), STEPS the steps per epoch (2000). NOT RUN ON A GPU YET: the GPU path is the CPU path
# with --device cuda; no session with a GPU has timed it (the tests run it tiny on the CPU).
set -euo pipefail
cd "$(dirname "$0")/.."

DATA="${1:?usage: training/reproduce.sh DATA_DIR}"
PIGGYBACK="${PIGGYBACK:-target/release/piggyback}"
PY="${PY:-.venv-train/bin/python}"
THREADS="${THREADS:-1}"
STEP="${STEP:-all}"
DEVICE="${DEVICE:-auto}"
if [ "$DEVICE" = auto ]; then
  DEVICE=$("$PY" -c 'import torch; print("cuda" if torch.cuda.is_available() else "cpu")' 2>/dev/null || echo cpu)
fi
if [ "$DEVICE" = cuda ]; then WIDTH="${WIDTH:-1}"; else WIDTH="${WIDTH:-0.25}"; fi
ONLY="${ONLY:-hacf heading}"
TRAIN_RUNS="${TRAIN_RUNS:-320}"
VAL_RUNS="${VAL_RUNS:-16}"
EVAL_RUNS="${EVAL_RUNS:-12}"
WIDE_RUNS="${WIDE_RUNS:-20}"
SIM=(--fps 0 --end seated)
[ -n "${RUN_MINUTES:-}" ] && SIM+=(--minutes "$RUN_MINUTES")
[ -n "${JOBS:-}" ] && SIM+=(--jobs "$JOBS")
mkdir -p "$DATA"

step() { [ "$STEP" = all ] || [ "$STEP" = "$1" ]; }

if step simulate; then
  # 320 training runs and 16 validation runs, stores drawn per run (built-in or procedural);
  # the evaluation runs are procedural stores only, from the test split's seeds: layouts,
  # mounts, robots and IMU noise that training never saw.
  # --end seated: the runs the shipped models were trained and measured on (--batch alone
  # now mixes the run endings: parked, end commands, two-try dockings)
  "$PIGGYBACK" simulate --batch --split train --count "$TRAIN_RUNS" "${SIM[@]}" --out-dir "$DATA/train"
  "$PIGGYBACK" simulate --batch --split val --count "$VAL_RUNS" "${SIM[@]}" --out-dir "$DATA/val"
  "$PIGGYBACK" simulate --batch --split test --store random --count "$EVAL_RUNS" "${SIM[@]}" --out-dir "$DATA/eval"
  if [ "${WIDE:-0}" = 1 ]; then
    # the widened simulator: each kind from its own index range (its own seeds)
    i=$TRAIN_RUNS
    wide() { # count first-index extra simulate flags...
      local n=$1 first=$2; shift 2
      "$PIGGYBACK" simulate --batch --split train --count "$n" --first-index "$first" "${SIM[@]}" "$@" \
        --out-dir "$DATA/train"
    }
    wide $((2 * WIDE_RUNS)) "$i" --pattern bounce --imu-rate-hz 100; i=$((i + 2 * WIDE_RUNS))
    wide "$WIDE_RUNS" "$i" --store diagonal-aisles --imu-rate-hz 200; i=$((i + WIDE_RUNS))
    wide "$WIDE_RUNS" "$i" --store random --dock-yaw-offset-deg random --imu-rate-hz 400; i=$((i + WIDE_RUNS))
    wide "$WIDE_RUNS" "$i" --imu-rate-hz 400
    "$PIGGYBACK" simulate --batch --split val --count 4 --first-index "$VAL_RUNS" "${SIM[@]}" \
      --pattern bounce --imu-rate-hz 100 --out-dir "$DATA/val"
  fi
fi

if step export; then
  "$PIGGYBACK" dataset export "$DATA"/train/*.mcap "$DATA"/val/*.mcap --stride 20 -o "$DATA/windows"
fi

SCORE_RUNS="${SCORE_RUNS:-0}"
SCORE_EVERY="${SCORE_EVERY:-5}"
SELECT_BY="${SELECT_BY:-val-loss}"

train() { # name minutes epochs [extra train.py flags]
  local name="$1" stop=(--max-minutes "$2")
  [ -n "$3" ] && stop=(--epochs "$3")
  shift 3
  local frame=hacf score=()
  [ "$name" = heading ] && frame=heading
  if [ "$SCORE_RUNS" -gt 0 ]; then
    mapfile -t runs < <(ls "$DATA"/val/*.mcap | head -n "$SCORE_RUNS")
    score=(--val-runs "${runs[@]}" --score-every "$SCORE_EVERY" --select-by "$SELECT_BY"
           --piggyback "$PIGGYBACK" --eval-config config/default.toml)
  fi
  "$PY" training/train.py --data "$DATA/windows" --out "$DATA/train-$name" --frame "$frame" \
    --width "$WIDTH" --batch-size 128 --lr 1e-4 --dropout 0.5 --patience 20 --seed 0 \
    --device "$DEVICE" --threads "$THREADS" --steps-per-epoch "${STEPS:-2000}" "${stop[@]}" \
    "${score[@]}" "$@"
}

if step train; then
  pids=()
  for name in $ONLY; do
    case $name in
      hacf) train hacf "${MINUTES_HACF:-105}" "${EPOCHS_HACF:-}" > "$DATA/train-hacf.log" 2>&1 & ;;
      heading) train heading "${MINUTES_HEADING:-60}" "${EPOCHS_HEADING:-}" > "$DATA/train-heading.log" 2>&1 & ;;
      *) echo "ONLY=$ONLY: unknown training '$name' (hacf, heading)" >&2; exit 2 ;;
    esac
    pids+=($!)
  done
  # each training's own status: a failed one stops the script after the logs' ends are shown
  failed=0
  for pid in "${pids[@]}"; do wait "$pid" || failed=1; done
  for name in $ONLY; do tail -n 3 "$DATA/train-$name.log"; done
  [ "$failed" = 0 ]
  if [ "${RIO:-0}" = 1 ]; then
    train rio "${MINUTES_RIO:-105}" "${EPOCHS_RIO:-}" --norm group --equivariance-weight 1 \
      > "$DATA/train-rio.log" 2>&1
    tail -n 3 "$DATA/train-rio.log"
  fi
fi

if step eval; then
  rio=()
  [ "${RIO:-0}" = 1 ] && rio=(--rio-model "$DATA/train-rio/model.onnx")
  models=()
  for name in $ONLY; do
    case $name in
      hacf) models+=(--model "$DATA/train-hacf/model.onnx") ;;
      heading) models+=(--heading-model "$DATA/train-heading/model.onnx") ;;
    esac
  done
  "$PIGGYBACK" eval "$DATA"/eval/*.mcap --config config/default.toml "${models[@]}" \
    "${rio[@]}" --json "$DATA/eval.json"
fi
