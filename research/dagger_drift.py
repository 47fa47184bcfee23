"""Six fine-tuning updates from a run's best checkpoint; after each, the teacher-forced loss and the STOP
probability at the goal states of 32 fixed training episodes (eval mode, no dropout).

Usage: python scripts/dagger_drift.py dagger|imitation [SAMPLE_TEMPERATURE] [DATA_ROOT] [RUN]
(defaults: temperature 1, data/world-full, runs/world-full-teacher; lr 3e-5, fresh AdamW, batch 16)
"""
import sys

import torch

from qad.models import Navigator
from qad.train.config import TrainConfig
from qad.train.rollout import imitation_loss, rollout
from qad.train.trainer import Trainer, load_data

mode = sys.argv[1]
temp = float(sys.argv[2]) if len(sys.argv) > 2 else 1.0
root = sys.argv[3] if len(sys.argv) > 3 else "data/world-full"
run = sys.argv[4] if len(sys.argv) > 4 else "runs/world-full-teacher"
torch.manual_seed(0)
data = load_data(root, "r2r", ["train"])
model = Navigator.from_pretrained(f"{run}/best")
cfg = TrainConfig.from_dict(dict(lr=3e-5, text_lr_mult=0.1, warmup_iters=0, imitation_iters=0, ml_weight=0.2,
                                 amp_cpu=True, val_splits=[], iters=100, batch_size=16, sample_temperature=temp,
                                 train_alg="dagger" if mode == "dagger" else "imitation"))
trainer = Trainer(model, cfg, data, f"/tmp/qad-dagger-drift-{mode}-{temp}", progress=False)
fixed = data.splits["train"][-32:]


def probe():
    model.eval()
    with torch.no_grad():
        res = rollout(model, trainer.env, fixed, data.tokenizer, mode="teacher")
        loss = float(imitation_loss(res, len(fixed)))
        stop = [float(torch.softmax(st.outputs.fused_logits[b].float(), -1)[0]) for st in res.steps
                for b in range(len(fixed)) if st.active[b] and int(st.labels[b]) == 0]
    model.train()
    return round(loss, 3), round(sum(stop) / len(stop), 3)


print("init: teacher-forced loss, STOP prob at goals", probe(), flush=True)
for it in range(6):
    batch = [trainer.train_eps[i] for i in range(16 * it, 16 * it + 16)]
    with trainer._autocast():
        loss, logs = trainer.step_fn(batch, it)
    trainer.optimizer.zero_grad()
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_(trainer.trained.parameters(), cfg.grad_clip)
    trainer.optimizer.step()
    trainer.scheduler.step()
    print(it, {k: round(v, 2) for k, v in logs.items()}, "grad norm", round(float(norm), 2), "probe", probe(), flush=True)
