#!/usr/bin/env bash
# The full-size PPN run: the method's network (416x416 input, d = 1024) trained on a GPU for a
# given time; `python -m train ppn` then evaluates it on the validation split (RUN/eval/), with the
# mean-pose baseline beside it.
#
#   bench/full_run.sh [--scene scenes/dice.yaml] [--data DIR] [--images 20000] [--minutes 60]
#                     [--out runs/full] [--batch-size 32] [--gpus 1] [--weights FILE] [-- extra ppn flags]
#
# --data: an existing dataset folder; without it the scene is rendered into DIR (default
#         data/<scene name>_<images>) first, with every CPU core as a renderer worker.
# --gpus N > 1 trains under torchrun with DistributedDataParallel (one process per GPU).
# --weights: a local yolov2.weights / darknet19_448.conv.23 for the encoder (nothing is downloaded).
# Everything after `--` goes to `python -m train ppn` unchanged (e.g. --rotation 6d).
# An interrupted run resumes when started again with the same --out.
set -euo pipefail
cd "$(dirname "$0")/.."

scene=scenes/dice.yaml data="" images=20000 minutes=60 out=runs/full batch=32 gpus=1 weights=""
extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --scene) scene=$2; shift 2 ;;
    --data) data=$2; shift 2 ;;
    --images) images=$2; shift 2 ;;
    --minutes) minutes=$2; shift 2 ;;
    --out) out=$2; shift 2 ;;
    --batch-size) batch=$2; shift 2 ;;
    --gpus) gpus=$2; shift 2 ;;
    --weights) weights=$2; shift 2 ;;
    --) shift; extra=("$@"); break ;;
    -h|--help) sed -n '2,15p' "$0"; exit 0 ;;
    *) echo "full_run.sh: unknown option $1 (see --help)" >&2; exit 2 ;;
  esac
done

make setup >/dev/null
py=.venv/bin/python
if ! $py -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)'; then
  echo "full_run.sh: no CUDA device visible to torch; the full PPN is meant for a GPU" \
       "(on this machine's CPU a training step takes about 1.1 s per image)." >&2
  [ "${FULL_RUN_ALLOW_CPU:-0}" = 1 ] || { echo "set FULL_RUN_ALLOW_CPU=1 to run anyway" >&2; exit 2; }
fi

if [ -z "$data" ]; then
  data="data/$(basename "$scene" .yaml)_${images}"
  .venv/bin/synthgen render "$scene" --images "$images" --out "$data" --workers "$(nproc)"
fi
.venv/bin/synthgen check "$data"

args=(--data "$data" --val "$data" --out "$out" --config full --epochs 10000 --max-minutes "$minutes"
      --batch-size "$batch" --workers 4 --val-every 0 --no-progress)
[ -n "$weights" ] && args+=(--weights "$weights")
if [ "$gpus" -gt 1 ]; then
  $py -m torch.distributed.run --standalone --nproc_per_node "$gpus" -m train ppn "${args[@]}" "${extra[@]}"
else
  $py -m train ppn "${args[@]}" "${extra[@]}"
fi
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null | sed 's/^/device: /' || true
echo "full_run.sh: the run is in $out (eval/report.json, learning_curve.png, predictions.png)"
