#!/usr/bin/env bash
# Reproduces the bundled default model and its model-card figures, on a CPU:
#   1. 240 procedural scenes (216 train, 24 held-out test), 24 frames at 224x224;
#   2. the `compact` preset trained on them at 224x224 (bf16 autocast, 2 torch threads);
#   3. the quality benchmark on the held-out scenes (benchmarks/results/quality.*);
#   4. the weights copied to backend/yonosplat/weights/default.{safetensors,json}.
# Usage: bash tools/train_default_model.sh [STEPS] [WORK_DIR]
# Re-running resumes an interrupted run from its last checkpoint.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
STEPS="${1:-1800}"
WORK="${2:-out/default_model}"
PY=.venv/bin/python

[ -f "$WORK/data/train/index.json" ] || $PY -c "
import torch; torch.set_num_threads(2)
from yonosplat.data.procedural import write_procedural_dataset
print(write_procedural_dataset('$WORK/data', scenes=240, frames=24, size=(224, 224), seed=0, test_fraction=0.1))"

$PY -m yonosplat.cli train --preset compact --data "$WORK/data" --steps "$STEPS" --out "$WORK/run" \
    --image-size 224x224 --min-views 2 --max-views 5 --targets 4 --min-gap 8 --lr 6e-4 --backbone-lr-mult 1.0 \
    --warmup 150 --t-start "$((STEPS * 9 / 14))" --t-end "$((STEPS * 13 / 14))" --gt-final 0.9 \
    --log-every 10 --val-every 200 --save-every 50 --seed 0 --threads 2 \
    $( [ -f "$WORK/run/training_state.pt" ] && echo --resume )

$PY tools/bundle_default_model.py "$WORK/run"
$PY benchmarks/bench_quality.py --data "$WORK/data" --checkpoint backend/yonosplat/weights/default.safetensors
