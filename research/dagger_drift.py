"""Six fine-tuning updates from a run's best checkpoint; after each, the teacher-forced loss and the STOP
probability at the goal states of 32 fixed training episodes (eval mode, no dropout).

Usage: python research/dagger_drift.py dagger|imitation [SAMPLE_TEMPERATURE] [DATA_ROOT] --run RUN
(defaults: temperature 1, data root data/world-full; the journal's run: --run runs/world-full-teacher;
lr 3e-5, fresh AdamW, batch 16)
"""
import argparse

import torch

from qad.models import Navigator
from qad.train.config import TrainConfig

try:   # the rollout in qad.agent, its losses in train/losses.py (after the train/ split)
    from qad.agent.rollout import rollout
    from qad.train.losses import imitation_loss
except ImportError:   # before it
    from qad.train.rollout import imitation_loss, rollout
from qad.train.trainer import Trainer

try:   # train/data.py after the train/ split, trainer.py before it
    from qad.train.data import load_data
except ImportError:
    from qad.train.trainer import load_data


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", choices=("dagger", "imitation"), help="the updates' training algorithm")
    parser.add_argument("temperature", nargs="?", type=float, default=1.0, help="sample_temperature (default 1)")
    parser.add_argument("data_root", nargs="?", default="data/world-full", help="default data/world-full")
    parser.add_argument("--run", required=True,
                        help="run directory whose best/ is loaded, e.g. runs/world-full-teacher")
    args = parser.parse_args(argv)
    mode, temp, root, run = args.mode, args.temperature, args.data_root, args.run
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
        print(it, {k: round(v, 2) for k, v in logs.items()}, "grad norm", round(float(norm), 2), "probe", probe(),
              flush=True)


if __name__ == "__main__":
    main()
