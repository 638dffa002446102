#!/usr/bin/env bash
# Reproduces the bundled default model and its model-card figures, on a CPU:
#   1. procedural ray-cast scenes with depth maps, 24 frames at 224x224: 240 scenes of seed 0
#      (216 train, 24 held-out test) and 144 more training scenes of seed 1;
#   2. the `compact` preset from scratch at 112x112 (bf16 autocast on the CPU), with the
#      point-map loss on the depth maps besides the paper's losses;
#   3. the weights copied to backend/yonosplat/weights/default.{safetensors,json};
#   4. the quality benchmark on the held-out scenes (benchmarks/results/quality.*).
# Usage: bash tools/train_default_model.sh [STEPS] [WORK_DIR]   (STEPS: of the last phase, default 1400)
# Re-running continues an interrupted phase (--resume) and skips finished ones.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
STEPS="${1:-1400}"
WORK="${2:-out/default_model}"
PY=.venv/bin/python

if [ ! -f "$WORK/data_extra/train/index.json" ]; then
  $PY -c "
import torch; torch.set_num_threads(2)
from yonosplat.data.procedural import write_procedural_dataset as write
print(write('$WORK/data', scenes=240, frames=24, size=(224, 224), seed=0, test_fraction=0.1))
print(write('$WORK/data_extra', scenes=144, frames=24, size=(224, 224), seed=1, test_fraction=0.0))"
fi

resume() { [ -f "$1/training_state.pt" ] && echo --resume || true; }
COMMON=(--data "$WORK/data" "$WORK/data_extra" --min-views 2 --max-views 5 --min-gap 8
        --backbone-lr-mult 1.0 --depth-weight 0.1 --log-every 10 --save-every 50 --threads 2 --seed 0)

# The run went in three phases, reproduced here as they ran: steps 0-600 of a 3000-step
# schedule with 4 targets; then, as steps grew slower (splats grow from sub-pixel to pixel
# size), steps 600-800 of a 2000-step schedule with 2 targets; then the rest of a shorter
# schedule of STEPS (1400) steps, to finish within the session.
$PY -m yonosplat.cli train --preset compact --steps 3000 --stop-at 600 --out "$WORK/stage1" --image-size 112x112 \
    --lr 3e-4 --warmup 100 --targets 4 --t-start 1800 --t-end 2550 --val-every 200 \
    "${COMMON[@]}" $(resume "$WORK/stage1")
$PY -m yonosplat.cli train --preset compact --steps 2000 --stop-at 800 --out "$WORK/stage1" --image-size 112x112 \
    --lr 3e-4 --warmup 100 --targets 2 --t-start 1200 --t-end 1700 --val-every 200 "${COMMON[@]}" --resume
$PY -m yonosplat.cli train --preset compact --steps "$STEPS" --out "$WORK/stage1" --image-size 112x112 \
    --lr 3e-4 --warmup 100 --targets 2 --t-start "$((STEPS * 6 / 10))" --t-end "$((STEPS * 85 / 100))" \
    --val-every 200 "${COMMON[@]}" --resume

$PY tools/bundle_default_model.py "$WORK/stage1" --image-size 224x224   # trained at 112, run at 224
$PY benchmarks/bench_quality.py --data "$WORK/data" --checkpoint backend/yonosplat/weights/default.safetensors
