"""Where one teacher-small training iteration spends its time (teacher forcing, batch 16, bf16 autocast where the
CPU has it).

Usage: python research/profile_step.py [DATA_ROOT]   (default data/world-full; threads from OMP_NUM_THREADS)
Prints seconds per iteration (3 timed after 2 warm-up), torch.profiler's top operators of one iteration, and
the instruction encoder's forward + backward time with SDPA and with eager attention.
"""
import argparse
import os
import tempfile
import time

import torch
from torch.profiler import ProfilerActivity, profile

from qad.data.text import load_text_encoder
from qad.models import Navigator, get_config
from qad.train.config import TrainConfig
from qad.train.trainer import Trainer

try:   # train/data.py after the train/ split, trainer.py before it
    from qad.train.data import load_data
except ImportError:
    from qad.train.trainer import load_data


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("data_root", nargs="?", default="data/world-full", help="default data/world-full")
    args = parser.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    root = args.data_root
    data = load_data(root, "r2r", ["train"])
    cfg = TrainConfig(lr=5e-4, text_lr_mult=0.1, warmup_iters=10, amp_cpu="auto", train_alg="imitation", iters=20,
                      batch_size=16, val_every=0)
    trainer = Trainer(Navigator(get_config("teacher-small")), cfg, data, tempfile.mkdtemp(), progress=False)


    def iteration():
        batch = [trainer.train_eps[i] for i in trainer.sampler.next()]
        with trainer._autocast():
            loss, _ = trainer.step_fn(batch, 0)
        trainer.optimizer.zero_grad()
        loss.backward()
        trainer.optimizer.step()


    for _ in range(2):
        iteration()
    start = time.perf_counter()
    for _ in range(3):
        iteration()
    print(f"{(time.perf_counter() - start) / 3:.2f} s per iteration (amp_cpu resolved to {trainer.cfg.amp_cpu})")
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        iteration()
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))

    ids = torch.randint(1000, 20000, (16, 40))
    mask = torch.ones(16, 40, dtype=torch.long)
    mask[:, 30:] = 0

    def text_step(encoder):
        with trainer._autocast():   # the training iteration's precision: bf16 where the CPU has it
            out = encoder(input_ids=ids, attention_mask=mask).last_hidden_state
        out.float().sum().backward()

    for impl in ("sdpa", "eager"):
        encoder = load_text_encoder(None, attn_implementation=impl)
        text_step(encoder)
        start = time.perf_counter()
        for _ in range(5):
            text_step(encoder)
        print(f"text encoder forward + backward, {impl}: {(time.perf_counter() - start) / 5:.3f} s")


if __name__ == "__main__":
    main()
