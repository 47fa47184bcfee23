"""Training configuration: one dataclass for pretraining, fine-tuning and distillation runs."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import ConfigError


VAL_SUBSETS = ("prefix", "spread")


def check_val_subset(how: str) -> str:
    if how not in VAL_SUBSETS:
        raise ConfigError(f"val_subset {how!r}: one of {', '.join(VAL_SUBSETS)}")
    return how


@dataclass
class TrainConfig:
    """Hyper-parameters of one run (saved as ``train_config.json`` in the run directory)."""

    dataset: str = "r2r"
    iters: int = 1000
    batch_size: int = 8
    lr: float = 1e-4
    optimizer: str = "adamw"              # "adamw" (betas 0.9, 0.98) or "sgd" (momentum 0.9)
    weight_decay: float = 0.01
    text_lr_mult: float = 1.0             # learning rate of the pretrained text encoder = lr * text_lr_mult
    warmup_iters: int = 100
    grad_clip: float = 5.0
    ema_decay: float = 0.0                # > 0: validate and keep as best/ an exponential moving average of the weights
    train_alg: str = "dagger"        # "dagger" (teacher forcing x ml_weight + sampled rollout) or "imitation"
    ml_weight: float = 0.2
    imitation_iters: int = 0              # dagger: the first N iterations are teacher forcing only (warm start)
    sample_temperature: float = 1.0       # dagger: act on softmax(logits / T); 0 = greedy (see docs/results.md)
    dagger_expert_prob: float = 0.0       # dagger: each sampled step takes the expert's action instead (DAgger's beta)
    og_weight: float = 1.0                # object grounding loss at goal viewpoints (REVERIE/SOON)
    progress_weight: float = 0.0          # > 0: progress monitor, the state regresses the progress to the goal
    max_steps: int = 15
    val_every: int = 200
    val_splits: tuple[str, ...] = ("val_seen", "val_unseen")
    val_max_episodes: int | None = None   # validate on this many episodes of each split (None: all)
    val_subset: str = "spread"            # which: "spread" (N evenly spaced, every house) or "prefix" (the first N)
    checkpoint_every: int | None = None   # also write last/ every N iterations (default: at validation)
    log_every: int = 10
    time_budget_s: float | None = None    # stop (validate, checkpoint) once this much training time has passed
    fit_schedule: bool = False            # with time_budget_s: at every validation, refit iters to what the rest
                                          # of the budget buys at the recent pace (the learning rate ends at 0)
    seed: int = 0
    amp: bool = True                      # bfloat16 autocast on CUDA
    amp_cpu: bool | str = False           # bfloat16 autocast on CPU too; "auto": where the CPU computes bfloat16
                                          # natively (AVX512-BF16/AMX: ~1.7x faster; elsewhere ~2.5x slower)
    blind: bool = False                   # blank every instruction (the instruction-blind control)
    train_split: str = "train"
    # distillation (fine-tuning stage)
    distill_alpha: float = 0.5            # L_D = alpha * NTD + (1 - alpha) * KL
    distill_weight: float = 1.0           # weight of L_D beside the student's own loss
    ntd_weighting: str = "adaptive"       # "adaptive" (paper) or "uniform"
    ntd_branches: tuple[str, ...] = ("local", "global")
    distill_method: str = "ntd"           # "ntd" (the paper's NTD + policy KL) or "magic" (attention+feature+logit)
    ntd_per_dim: bool = True              # divide NTD by the query width d (paper: raw sum; see docs)
    use_ntd: bool = True
    use_kl: bool = True
    # pretraining
    pretrain_tasks: dict[str, float] = field(default_factory=lambda: {"mlm": 1.0, "sap": 1.0})
    mask_prob: float = 0.15

    def __post_init__(self):
        check_val_subset(self.val_subset)
        if self.amp_cpu not in (True, False, "auto"):
            raise ConfigError(f"amp_cpu {self.amp_cpu!r}: true, false or \"auto\"")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict, source: str = "<config>") -> "TrainConfig":
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ConfigError(f"{source}: unknown training option(s) {', '.join(unknown)}")
        kwargs = {k: tuple(v) if isinstance(v, list) and isinstance(getattr(cls(), k), tuple) else v
                  for k, v in data.items()}
        return cls(**kwargs)

    def save(self, path: str | Path) -> None:
        from ..paths import atomic_write_text

        atomic_write_text(path, json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> "TrainConfig":
        return cls.from_dict(json.loads(Path(path).read_text()), str(path))


# Named training recipes (``--train-config NAME``): the options docs/results.md's benchmark runs were made with.
TRAIN_PRESETS: dict[str, dict] = {
    # teacher-small on 2 CPU cores (docs/results.md "Training on the built-in world"): a large learning rate with
    # a short warm-up, the pretrained text encoder at a tenth of it, bfloat16 autocast where the CPU computes it
    # natively, val_unseen only
    "cpu": {"lr": 5e-4, "text_lr_mult": 0.1, "warmup_iters": 10, "imitation_iters": 300, "amp_cpu": "auto",
            "val_splits": ["val_unseen"], "log_every": 5},
}
TRAIN_PRESETS["cpu-ema"] = {**TRAIN_PRESETS["cpu"], "ema_decay": 0.999}   # plus weight averaging (session 6)
# student-small distilled from it (docs/results.md "Distillation on the built-in world"): twice the learning rate
TRAIN_PRESETS["cpu-student"] = {"lr": 1e-3, "text_lr_mult": 0.1, "warmup_iters": 10, "train_alg": "imitation",
                                "amp_cpu": "auto", "val_splits": ["val_unseen"], "log_every": 10}


def train_options(spec: str | None) -> dict:
    """The options of ``--train-config``: a preset name of ``TRAIN_PRESETS`` or a JSON file of TrainConfig
    fields (checked against them); ``{}`` for none."""
    if not spec:
        return {}
    if spec in TRAIN_PRESETS:
        return dict(TRAIN_PRESETS[spec])
    path = Path(spec)
    if not path.is_file():
        raise ConfigError(f"--train-config {spec}: neither a preset ({', '.join(TRAIN_PRESETS)}) nor a file")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ConfigError(f"{path}: not JSON ({err})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a JSON object of training options expected")
    TrainConfig.from_dict(data, str(path))   # unknown names are reported here, with the file
    return data


PRETRAIN_TASKS = ("mlm", "sap", "og")


def parse_task_mix(items) -> dict[str, float]:
    """``["mlm=1", "sap=2"]`` -> ``{"mlm": 1.0, "sap": 2.0}`` (a bare name weighs 1)."""
    tasks = {}
    for item in items:
        name, _, ratio = item.partition("=")
        if name not in PRETRAIN_TASKS:
            raise ConfigError(f"--tasks: unknown task {name!r} ({', '.join(PRETRAIN_TASKS)})")
        try:
            tasks[name] = float(ratio or 1.0)
        except ValueError:
            raise ConfigError(f"--tasks: bad ratio in {item!r}") from None
    return tasks
