"""Training configuration: one dataclass for pretraining, fine-tuning and distillation runs."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from ..data.annotations import SPLIT_NAME, is_split_name
from ..errors import ConfigError
from ..eval.rollouts import VAL_SUBSETS
from ..schema import (
    Rule,
    above,
    at_least,
    between,
    check_dict,
    check_fields,
    distinct,
    each,
    every,
    keys_in,
    not_empty,
    one_of,
    values,
)
from .tasks import TASKS, get_task

TRAIN_ALGS = ("dagger", "imitation")
OPTIMIZERS = ("adamw", "sgd")
NTD_WEIGHTINGS = ("adaptive", "uniform")
NTD_BRANCHES = ("local", "global")
DISTILL_METHODS = ("ntd", "magic")
PRETRAIN_TASKS = ("mlm", "sap", "og")
TEACHER_CACHE_MODES = ("auto", "memory", "disk", "off")  # qad.train.teacher_cache


@dataclass
class TrainConfig:
    """Hyper-parameters of one run (saved as ``train_config.json`` in the run directory)."""

    dataset: str = "r2r"
    iters: int = 1000
    batch_size: int = 8
    lr: float = 1e-4
    optimizer: str = "adamw"  # "adamw" (betas 0.9, 0.98) or "sgd" (momentum 0.9)
    weight_decay: float = 0.01
    text_lr_mult: float = 1.0  # learning rate of the pretrained text encoder = lr * text_lr_mult
    warmup_iters: int = 100
    grad_clip: float = 5.0
    ema_decay: float = 0.0  # > 0: validate and keep as best/ an exponential moving average of the weights
    train_alg: str = "dagger"  # "dagger" (teacher forcing x ml_weight + sampled rollout) or "imitation"
    ml_weight: float = 0.2
    imitation_iters: int = 0  # dagger: the first N iterations are teacher forcing only (warm start)
    sample_temperature: float = 1.0  # dagger: act on softmax(logits / T); 0 = greedy (see docs/results.md)
    dagger_expert_prob: float = 0.0  # dagger: each sampled step takes the expert's action instead (DAgger's beta)
    og_weight: float = 1.0  # object grounding loss at goal viewpoints (REVERIE/SOON)
    progress_weight: float = 0.0  # > 0: progress monitor, the state regresses the progress to the goal
    max_steps: int = 15
    val_every: int = 200
    val_splits: tuple[str, ...] = ("val_seen", "val_unseen")
    val_max_episodes: int | None = None  # validate on this many episodes of each split (None: all)
    val_subset: str = "spread"  # which: "spread" (N evenly spaced, every house) or "prefix" (the first N)
    checkpoint_every: int | None = None  # also write last/ every N iterations (default: at validation)
    log_every: int = 10
    max_nonfinite_steps: int = 5  # a NaN/inf loss or gradient norm skips the step; this many in a row stop the run
    time_budget_s: float | None = None  # stop (validate, checkpoint) once this much training time has passed
    patience: int = 0  # > 0: stop once this many validations in a row have not beaten best/ (its plateau)
    fit_schedule: bool = False  # with time_budget_s: at every validation, refit iters to what the rest
    # of the budget buys at the recent pace (the learning rate ends at 0)
    seed: int = 0
    amp: bool = True  # bfloat16 autocast on CUDA
    amp_cpu: bool | str = False  # bfloat16 autocast on CPU too; "auto": where the CPU computes bfloat16 and a probe
    # of the model's own training step finds it faster (``trainer.probe_cpu_autocast``; run.json records the probe)
    # natively (AVX512-BF16/AMX: ~1.7x faster; elsewhere ~2.5x slower)
    blind: bool = False  # blank every instruction (the instruction-blind control)
    train_splits: tuple[str, ...] = ("train",)  # episodes of every one join training: split names or annotation files
    # distillation (fine-tuning stage)
    distill_alpha: float = 0.5  # L_D = alpha * NTD + (1 - alpha) * KL
    distill_weight: float = 1.0  # weight of L_D beside the student's own loss
    ntd_weighting: str = "adaptive"  # "adaptive" (paper) or "uniform"
    ntd_branches: tuple[str, ...] = ("local", "global")
    distill_method: str = "ntd"  # "ntd" (the paper's NTD + policy KL) or "magic" (attention+feature+logit)
    ntd_per_dim: bool = True  # divide NTD by the query width d (paper: raw sum; see docs)
    use_ntd: bool = True
    use_kl: bool = True
    distill_obj_kl: bool = True  # goal tasks: the KL term also matches the object scores (paper: actions only)
    teacher_cache: str = "auto"  # the teacher's outputs in teacher-forced stages computed once, reused every epoch:
    # "auto" (in memory where they fit, else on disk under qad's cache), "memory", "disk", or "off" (teacher online)
    # pretraining
    pretrain_tasks: dict[str, float] = field(default_factory=lambda: {"mlm": 1.0, "sap": 1.0})
    mask_prob: float = 0.15

    def __post_init__(self):
        for name in ("val_splits", "ntd_branches", "train_splits"):  # JSON lists -> tuples
            if isinstance(getattr(self, name, None), list):
                setattr(self, name, tuple(getattr(self, name)))
        check_fields(self, TRAIN_RULES)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict, source: str = "<config>") -> "TrainConfig":
        """A config from a dict of its fields (the rest default); every value is checked against the annotations
        and ``TRAIN_RULES``, errors name ``source`` (a file, or "command line")."""
        data = _upgrade(data, source)
        check_dict(cls, data, TRAIN_RULES, source)
        try:
            return cls(**data)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None

    def save(self, path: str | Path) -> None:
        from ..paths import atomic_write_text

        atomic_write_text(path, json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> "TrainConfig":
        from ..paths import read_json

        return cls.from_dict(read_json(path), str(path))


def _upgrade(data: dict, source: str) -> dict:
    """Older saved configs: ``train_split: NAME`` is ``train_splits: [NAME]``."""
    if not isinstance(data, dict) or "train_split" not in data:
        return data
    if "train_splits" in data:
        raise ConfigError(f"{source}: give train_splits or the older train_split, not both")
    data = dict(data)
    old = data.pop("train_split")
    data["train_splits"] = [old] if isinstance(old, str) else old
    return data


# Ranges and choices of TrainConfig's fields (the types come from its annotations; qad.schema checks both).
TRAIN_RULES = {
    "dataset": one_of(*TASKS),
    "iters": at_least(1),
    "batch_size": at_least(1),
    "patience": at_least(0),
    "lr": above(0),
    "optimizer": one_of(*OPTIMIZERS),
    "weight_decay": at_least(0),
    "text_lr_mult": at_least(0),  # 0 freezes the text encoder
    "warmup_iters": at_least(0),
    "grad_clip": at_least(0),  # 0: no clipping
    "ema_decay": between(0, 1, hi_open=True),
    "train_alg": one_of(*TRAIN_ALGS),
    "ml_weight": at_least(0),
    "imitation_iters": at_least(0),
    "sample_temperature": at_least(0),  # 0: greedy
    "dagger_expert_prob": between(0, 1),
    "og_weight": at_least(0),
    "progress_weight": at_least(0),
    "max_steps": at_least(1),
    "val_every": at_least(0),  # 0: no validation during training
    "val_max_episodes": at_least(1),
    "val_subset": one_of(*VAL_SUBSETS),
    "checkpoint_every": at_least(1),
    "log_every": at_least(1),
    "time_budget_s": above(0),
    "seed": between(0, 2**32 - 1),  # numpy's seed range
    "amp_cpu": one_of(True, False, "auto"),
    # a name with a NUL byte (JSON "\u0000") reached os.stat's ValueError: refused here, naming the file
    "train_splits": every(
        not_empty(), each(Rule(lambda s: s != "" and s.isprintable(), "a name without control characters"))
    ),
    "val_splits": every(each(Rule(is_split_name, SPLIT_NAME)), distinct()),
    "distill_alpha": between(0, 1),
    "distill_weight": at_least(0),
    "ntd_weighting": one_of(*NTD_WEIGHTINGS),
    "ntd_branches": every(each(one_of(*NTD_BRANCHES)), distinct()),
    "distill_method": one_of(*DISTILL_METHODS),
    "teacher_cache": one_of(*TEACHER_CACHE_MODES),
    "pretrain_tasks": every(
        keys_in(*PRETRAIN_TASKS),
        values(at_least(0)),
        Rule(lambda v: any(x > 0 for x in v.values()), "at least one ratio > 0"),
    ),
    "mask_prob": between(0, 1, lo_open=True),
    "max_nonfinite_steps": at_least(1),  # the trainer stops at max(1, N) non-finite steps in a row
}

# Named training recipes (``--train-config NAME``): the options docs/results.md's benchmark runs were made with.
TRAIN_PRESETS: dict[str, dict] = {
    # teacher-small on 2 CPU cores (docs/results.md "Training on the built-in world"): a large learning rate with
    # a short warm-up, the pretrained text encoder at a tenth of it, bfloat16 autocast where the CPU computes it
    # natively, val_unseen only
    "cpu": {
        "lr": 5e-4,
        "text_lr_mult": 0.1,
        "warmup_iters": 10,
        "imitation_iters": 300,
        "amp_cpu": "auto",
        "val_splits": ["val_unseen"],
        "log_every": 5,
    },
}
TRAIN_PRESETS["cpu-ema"] = {**TRAIN_PRESETS["cpu"], "ema_decay": 0.999}  # plus weight averaging (session 6)
# student-small distilled from it (docs/results.md "Distillation on the built-in world"): twice the learning rate
TRAIN_PRESETS["cpu-student"] = {
    "lr": 1e-3,
    "text_lr_mult": 0.1,
    "warmup_iters": 10,
    "train_alg": "imitation",
    "amp_cpu": "auto",
    "val_splits": ["val_unseen"],
    "log_every": 10,
}


# The paper's recipes ("Implementation Details"): fine-tuning at batch 12 (R2R, REVERIE) or 5 (RxR, SOON), learning
# rate 2e-5, up to 100k iterations; pretraining on MLM + SAP (+ OG for the goal tasks); NTD unnormalised, alpha 0.5,
# policy KL over the actions only. Pair them with the teacher-paper / student-paper model presets.
_PAPER = {
    "lr": 2e-5,
    "iters": 100_000,
    "ntd_per_dim": False,
    "distill_alpha": 0.5,
    "distill_obj_kl": False,
    "ntd_weighting": "adaptive",
    "distill_method": "ntd",
}
for _name, _batch, _tasks in (
    ("r2r", 12, ("mlm", "sap")),
    ("reverie", 12, ("mlm", "sap", "og")),
    ("rxr", 5, ("mlm", "sap")),
    ("soon", 5, ("mlm", "sap", "og")),
):
    TRAIN_PRESETS[f"paper-{_name}"] = {
        **_PAPER,
        "dataset": _name,
        "batch_size": _batch,
        "pretrain_tasks": {task: 1.0 for task in _tasks},
    }
# the paper's pretraining stage itself (``qad pretrain --train-config paper-pretrain``): batch 48, lr 5e-5, 300k
TRAIN_PRESETS["paper-pretrain"] = {**_PAPER, "lr": 5e-5, "iters": 300_000, "batch_size": 48}
# ``qad demo`` and ``qad reproduce`` (a minutes-to-hours CPU budget): teacher forcing only, a 5-iteration warm-up,
# the text encoder at a tenth of the learning rate, bfloat16 autocast where the CPU computes it natively; the student
# at twice the teacher's learning rate
TRAIN_PRESETS["demo-teacher"] = {
    "train_alg": "imitation",
    "lr": 5e-4,
    "text_lr_mult": 0.1,
    "warmup_iters": 5,
    "amp_cpu": "auto",
    "val_splits": ["val_unseen"],
}
TRAIN_PRESETS["demo-student"] = {**TRAIN_PRESETS["demo-teacher"], "lr": 1e-3}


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
    from ..paths import read_json

    data = read_json(path)
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a JSON object of training options expected")
    TrainConfig.from_dict(data, str(path))  # unknown names are reported here, with the file
    return data


def make_train_config(recipe=None, source: str = "command line", **fields) -> TrainConfig:
    """A run's TrainConfig: the ``recipe`` (a ``TRAIN_PRESETS`` name, a JSON file of fields, a dict of them, or
    None), ``fields`` over it, then the dataset's defaults (``max_steps``, ``pretrain_tasks``) for what neither
    sets. Errors name ``source``."""
    base = dict(recipe) if isinstance(recipe, dict) else train_options(recipe)
    base.update(fields)
    task = get_task(base.get("dataset", TrainConfig.dataset))
    base.setdefault("max_steps", task.max_steps)
    base.setdefault("pretrain_tasks", {name: 1.0 for name in task.pretrain_tasks})
    return TrainConfig.from_dict(base, source)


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
