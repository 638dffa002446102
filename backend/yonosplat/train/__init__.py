"""Training YoNoSplat networks (`yonosplat train`, also under torchrun).

    schedule.py     learning-rate warm-up + cosine decay; mix-forcing probability
    losses.py       MSE, opacity, intrinsics and relative-pose losses on tensors
    mix_forcing.py  ground-truth targets expressed in the predicted context frame
    objective.py    one batch: network -> Gaussians -> target renders -> weighted loss
    optim.py        AdamW with a lower learning rate for the pretrained encoder/decoder
    batches.py      per-rank batches from yonosplat.data, resumable at any step
    state.py        RUN/training_state.pt (optimizer, step, generators), weights_only-safe
    run_files.py    RUN/metrics.jsonl, RUN/loss.png, RUN/val/step_XXXXXX.png
    ddp.py          torchrun environment, gloo/NCCL, averaged logging
    loop.py         the loop itself: TrainSettings -> train()

Typical use:

    yonosplat train --preset small --data data/synthetic --steps 20000 --out runs/small
    yonosplat train --out runs/small --steps 30000 --resume          # continue, same data
    torchrun --nproc_per_node=2 -m yonosplat.cli train --preset tiny --data D --steps 100 --out R
"""
