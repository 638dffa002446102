#!/usr/bin/env bash
# Reproduces the bundled default model and its model-card figures, on a CPU:
#   1. 200 procedural scenes (180 train, 20 held-out test), 24 frames at 112x112;
#   2. the `tiny` preset trained on them (bf16 autocast, one thread per process);
#   3. the quality benchmark on the held-out scenes (benchmarks/results/quality.*);
#   4. the weights copied to backend/yonosplat/weights/default.{safetensors,json}.
# Usage: bash tools/train_default_model.sh [STEPS] [WORK_DIR]
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
STEPS="${1:-1200}"
WORK="${2:-out/default_model}"
PY=.venv/bin/python
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"   # on 2 cores one thread is much faster (no oversubscription)

$PY -c "
import torch; torch.set_num_threads(1)
from yonosplat.data.procedural import write_procedural_dataset
print(write_procedural_dataset('$WORK/data', scenes=200, frames=24, size=(112, 112), seed=0, test_fraction=0.1))"

$PY -m yonosplat.cli train --preset tiny --data "$WORK/data" --steps "$STEPS" --out "$WORK/run" \
    --image-size 112x112 --min-views 2 --max-views 4 --targets 2 --lr 1e-3 --backbone-lr-mult 1.0 \
    --warmup 100 --t-start "$((STEPS / 2))" --t-end "$((STEPS * 5 / 6))" --log-every 10 --val-every 250 \
    --save-every 50 --seed 0 $( [ -f "$WORK/run/training_state.pt" ] && echo --resume )

$PY tools/bundle_default_model.py "$WORK/run"
$PY benchmarks/bench_quality.py --data "$WORK/data" --checkpoint backend/yonosplat/weights/default.safetensors
