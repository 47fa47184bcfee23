"""Runs, the library's API under the command line: ``run`` (one training stage of a ``plan.RunPlan``), ``distill``
(both distillation stages of a ``plan.DistillPlan``), ``predict`` (a run's predictions on a split); ``train`` and
``distill_student`` build the plan from typed arguments and run it. ``qad.commands`` alone turns flags into them."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import ConfigError, DataError
from ..paths import atomic_write_text, file_sha256, link_or_copy, read_json
from .config import TrainConfig
from .plan import (
    DEFAULT_MODEL,
    DISTILL_STAGES,
    DistillPlan,
    FeatureFiles,
    ModelSource,
    RunPlan,
    checkpoint_dir,
    distill_stages_record,
    model_config,
    plan_distill,
    plan_run,
    read_run_record,
    teacher_checkpoint,
)
from .tasks import get_task

__all__ = [
    "DEFAULT_MODEL",
    "DistillPlan",
    "DistillResult",
    "RunPlan",
    "RunResult",
    "checkpoint_dir",
    "distill",
    "distill_student",
    "model_config",
    "plan_distill",
    "plan_run",
    "predict",
    "run",
    "stage_done",
    "train",
]


@dataclass(frozen=True)
class RunResult:
    """What a training stage did: its folder and stage, the iteration it reached, its best validation (``{"iter",
    "score", "metrics"}``; None before any), the seconds it trained in this call, why it ended (``finished_by``:
    ``trainer.FINISHED_BY``) and whether it had already finished (``finished_before``: then nothing was done)."""

    out: Path
    stage: str
    iter: int
    best: dict | None
    seconds: float
    finished_by: str | None
    finished_before: bool = False

    @property
    def summary(self) -> dict:
        """The trainer's summary: ``{"iter", "best", "seconds"}``."""
        return {"iter": self.iter, "best": self.best, "seconds": self.seconds}


@dataclass(frozen=True)
class DistillResult:
    """What a distillation did: the ``stages`` it trained in this call (``pretrain``, ``finetune``; a finished one
    is left out) and the student's checkpoint ``best`` (``out/best``)."""

    out: Path
    stages: dict[str, RunResult]
    best: Path

    @property
    def summary(self) -> dict:
        """Each stage's trainer summary by its name."""
        return {name: result.summary for name, result in self.stages.items()}


def mix_features(data, files, cfg, img_dim) -> None:
    """``data.features`` becomes a FeatureMix of its own store and ``files[1:]``: each training episode reads
    one drawn with ``cfg.seed`` (validation the first); every file must cover the training scans."""
    from ..data.augment import FeatureMix
    from ..data.features import FeatureStore

    stores = [data.features, *(FeatureStore(f, dim=img_dim or data.features.dim) for f in files[1:])]
    train = [ep for split in cfg.train_splits for ep in data.splits[str(split)]]
    mix = FeatureMix(stores, seed=cfg.seed, train_ids={ep.instr_id for ep in train})
    for scan in {ep.scan for ep in train}:
        mix.check_covers(scan, data.graphs[scan].viewpoints)
    data.features = mix


def feature_widths(source: ModelSource | None, config, paths, grounding: bool) -> tuple[int, int | None, dict]:
    """The widths the run's model reads: (img_feat_dim, obj_feat_dim or None for the file's width, the changes a
    fresh model's ``config`` takes). A trained model (``source`` None: one built by the caller) keeps its widths;
    a fresh one takes the view file's width unless its config file states img_feat_dim, except that a file
    ``img_feat_dim + 1000`` wide (DUET's features + logits) is read as ``img_feat_dim``."""
    from ..data.features import LOGITS, first_width, note

    if source is None or source.trained:
        return config.img_feat_dim, config.obj_feat_dim or config.img_feat_dim, {}
    img, changes = config.img_feat_dim, {}
    width = first_width(paths.views)
    if not source.states("img_feat_dim") and width not in (None, img, img + LOGITS):
        note(
            f"{paths.views}: view features {width} wide: the new model reads all {width} columns "
            f"(img_feat_dim {width}; {source.name} has {img})"
        )
        img = changes["img_feat_dim"] = width
    obj = config.obj_feat_dim or None
    if obj is None and grounding and paths.objects is not None and first_width(paths.objects, True) == img + LOGITS:
        obj = img
    return img, obj, changes


def build_model(source: ModelSource, config, device: str, obj_feat_dim: int = 0):
    """The model a run starts from: its ``source``'s checkpoint (resume, init), or a fresh one of ``config`` (with an
    object projection of width ``obj_feat_dim`` for goal-oriented data)."""
    from ..models import Navigator

    if source.checkpoint is not None:
        return Navigator.from_pretrained(source.checkpoint).to(device)
    if obj_feat_dim and not config.obj_feat_dim:
        config = config.replace(obj_feat_dim=obj_feat_dim)
    return Navigator(config).to(device)


def used_feature_files(data) -> dict:
    """run.json's record of the feature files a run read: ``view_features``/``object_features`` are the
    user-supplied files (a flag or the root's features/), None where the builder's output was read (found
    again from the data root); ``features_read`` lists the files actually read."""
    from ..data.feature_builder import default_out_dir

    built = default_out_dir(data.root).resolve()
    read: dict[str, Any] = {
        "views": str(Path(data.features.path).resolve()),
        "objects": str(Path(data.objects.path).resolve()) if data.objects is not None else None,
    }
    return {
        "view_features": None if Path(read["views"]).parent == built else read["views"],
        "object_features": None
        if read["objects"] is None or Path(read["objects"]).parent == built
        else read["objects"],
        "features_read": read,
    }


FEATURE_ROLES = {"views": "--view-features", "objects": "--object-features", "mix": "--view-features (an augmentation)"}
# run.json's digests of every file a run reads, by record: a resume reads the same bytes (``check_same_inputs``;
# the root's graphs first, since the features built from a root change with them)
DIGEST_RECORDS = ("connectivity_digests", "annotation_digests", "feature_digests")


def file_digest(path) -> dict | None:
    """One file as run.json records what a run read: ``{"file", "bytes", "sha256"}`` (None where there is none)."""
    from ..paths import file_sha256

    if path is None:
        return None
    path = Path(path).resolve()
    return {"file": str(path), "bytes": path.stat().st_size, "sha256": file_sha256(path)}


def feature_digests(views, objects=None, mix=()) -> dict:
    """run.json's ``feature_digests``: each feature file a run reads (``views``, ``objects``, an augmentation's
    ``mix``) as ``file_digest`` records it, None where there is none; a resume reads the same bytes."""
    return {"views": file_digest(views), "objects": file_digest(objects), "mix": [file_digest(p) for p in mix]}


def input_digests(data, recipe: TrainConfig) -> dict:
    """run.json's digests of the files a run reads (``DIGEST_RECORDS``): its feature files, each training and
    validation entry's annotation file (by the entry as given), each scan's connectivity file (the scans of its
    episodes)."""
    from ..data.annotations import split_source

    entries = dict.fromkeys(str(s) for s in [*recipe.train_splits, *recipe.val_splits])
    scans = sorted({ep.scan for episodes in data.splits.values() for ep in episodes})
    return {
        "feature_digests": _digests_of(data),
        "annotation_digests": {e: file_digest(split_source(data.root, recipe.dataset, e)) for e in entries},
        "connectivity_digests": {s: file_digest(data.graphs.conn_dir / f"{s}_connectivity.json") for s in scans},
    }


def _flat_digests(name: str, record: dict) -> dict[str, Any]:
    """A digest record by what each entry is of: ``views``, ``objects``, ``mix 0``... for the feature files, the
    split entry or the scan for the others."""
    if name != "feature_digests":
        return dict(record)
    flat = {"views": record.get("views"), "objects": record.get("objects")}
    mix = record.get("mix")
    if isinstance(mix, list):
        flat.update({f"mix {i}": entry for i, entry in enumerate(mix)})
    elif mix is not None:
        flat["mix"] = mix  # damaged: refused as an entry
    return flat


def _what_and_remedy(name: str, key: str) -> tuple[str, str]:
    if name == "feature_digests":
        return "", f"pass that one with {FEATURE_ROLES[key.split()[0]]}"
    if name == "annotation_digests":
        return f"the annotation file of {key}, ", "put that file back"
    return f"the connectivity file of scan {key}, ", "put that file back"


def check_same_inputs(plan: RunPlan, data) -> None:
    """A resumed run reads the files it trained on: each digest run.json records (``DIGEST_RECORDS``: its feature,
    annotation and connectivity files) against the file ``data`` reads now (a moved feature file is fine, other
    bytes are not). ConfigError naming the file; a damaged record a DataError naming run.json and the entry; a run
    recorded before a kind of digest is not checked for it, and says so on stderr."""
    info = read_run_record(plan.out / "run.json")
    now = input_digests(data, plan.recipe)
    missing = []
    for name in DIGEST_RECORDS:
        recorded = info.get(name)
        if recorded is None:  # a run recorded before these digests: said, never passed over silently
            missing.append(name.split("_")[0])
            continue
        was, given = _flat_digests(name, recorded), _flat_digests(name, now[name])
        for key, entry in was.items():
            if entry is not None and not _a_digest(entry):  # damaged: refused, never a check skipped
                raise DataError(plan.out / "run.json", f"{name} {key}: not a digest record ({entry!r:.60})")
        for key in dict.fromkeys([*was, *given]):
            old, new = was.get(key), given.get(key)
            if (old or {}).get("sha256") != (new or {}).get("sha256"):
                what, remedy = _what_and_remedy(name, key)
                raise ConfigError(
                    f"--resume {plan.out}: {what}{_named(new)} is not the file this run trained on ({_named(old)}); "
                    f"{remedy}, or start a new run in another --out"
                )
    if missing:
        kinds = " or ".join([", ".join(missing[:-1]), missing[-1]] if len(missing) > 1 else missing)
        print(
            f"qad: note: {plan.out}: its run.json records no {kinds} digests (older qad); those "
            "files cannot be checked against the ones it trained on",
            file=sys.stderr,
            flush=True,
        )


def _a_digest(entry) -> bool:
    """``entry`` is what ``file_digest`` writes for one file: ``{"file": str, "bytes": int, "sha256": str}``."""
    return (
        isinstance(entry, dict)
        and isinstance(entry.get("file"), str)
        and isinstance(entry.get("sha256"), str)
        and type(entry.get("bytes")) is int
    )


def _named(digest: dict | None) -> str:
    if not digest:
        return "no file"
    return f"{digest['file']} ({digest['bytes']} bytes, sha256 {digest['sha256'][:12]})"


def write_run_info(plan: RunPlan, data=None, heading_rule: str | None = None, amp_probe: dict | None = None) -> None:
    """A new run's run.json: its stage, data root, dataset, model config and init as the plan names them, the
    heading rule its episodes ran under (its model's), the feature files it read (``used_feature_files``; an
    augmentation's mix), the digests of the files it read (``input_digests``), what the bfloat16 autocast probe
    measured (``trainer.probe_cpu_autocast``, where it ran), its warnings, the command, the time."""
    mix: Any = getattr(data, "features", None) if data is not None else None
    mix = (
        {
            "view_feature_mix": [str(Path(p).resolve()) for p in mix.paths],
            "feature_mix_seed": mix.seed,
            "feature_mix_rule": "one file per training episode, drawn uniformly; validation the first",
        }
        if hasattr(mix, "for_episode")
        else {}
    )
    info = {
        "stage": plan.stage,
        "data_root": str(plan.data_root.resolve()),
        "dataset": plan.recipe.dataset,
        "config": plan.model.name,
        "init": plan.model.init,
        **({"heading_rule": heading_rule} if heading_rule else {}),
        **(used_feature_files(data) if data is not None else {}),
        **mix,
        **(input_digests(data, plan.recipe) if data is not None else {}),
        **({"amp_probe": amp_probe} if amp_probe else {}),
        **({"warnings": list(plan.warnings)} if plan.warnings else {}),
        "command": " ".join(sys.argv),
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    atomic_write_text(plan.out / "run.json", json.dumps(info, indent=1))


def _digests_of(data) -> dict:
    store = data.features
    mix = [Path(p) for p in store.paths] if hasattr(store, "for_episode") else []
    objects = data.objects.path if data.objects is not None else None
    return feature_digests(mix[0] if mix else store.path, objects, mix)


def run(
    plan: RunPlan,
    *,
    device: str = "cpu",
    progress: bool = True,
    step_factory=None,
    modules_fn=None,
    model=None,
) -> RunResult:
    """Run the training stage ``plan`` (``plan.plan_run`` for a new run, ``RunPlan.from_run`` to resume one) into
    ``plan.out``: a resumed run goes on exactly where it stopped; one that had finished (its iterations, time budget
    or plateau) says so in one line and trains nothing.

    ``step_factory(trainer) -> step_fn`` selects the stage's losses, ``modules_fn(model) -> {name: module}`` adds
    trained modules (heads, projections); ``model``: a built model to train instead of the plan's. The directory is
    checked writable and locked first (``rundir.run_directory``); SIGTERM ends the run like SIGINT."""
    from .rundir import run_directory

    if plan.resume and not plan.out.is_dir():
        raise ConfigError(f"--resume {plan.out}: no such run directory")
    with run_directory(plan.out, kind="train"):
        return _run(plan, device, progress, step_factory, modules_fn, model)


def train(
    out,
    recipe: TrainConfig | None = None,
    model=None,
    data_root=None,
    *,
    init=None,
    resume: bool = False,
    view_features=None,
    object_features=None,
    text_encoder=None,
    train_on_val: bool = False,
    device: str = "cpu",
    progress: bool = True,
    stage: str = "train",
    step_factory=None,
    modules_fn=None,
) -> RunResult:
    """``run`` of the plan these arguments give (``plan.plan_run``'s; on ``resume`` the run's saved one, the
    feature files given replacing those recorded): ``qad.train(...)``, ``from qad import train``."""
    if resume:
        plan = RunPlan.from_run(out, FeatureFiles.of(view_features, object_features), stage)
    else:
        if recipe is None:
            raise ConfigError(f"{out}: a new run needs its training config")
        plan = plan_run(
            out,
            recipe,
            model,
            init=init,
            data_root=data_root,
            view_features=view_features,
            object_features=object_features,
            text_encoder=text_encoder,
            train_on_val=train_on_val,
            stage=stage,
        )
    return run(plan, device=device, progress=progress, step_factory=step_factory, modules_fn=modules_fn)


def _run(plan: RunPlan, device: str, progress: bool, step_factory, modules_fn, model) -> RunResult:
    from .trainer import Trainer, seed_everything

    _prepare(plan)
    if plan.resume and stage_done(plan.out):
        return _finished_before(plan)
    cfg = plan.recipe
    seed_everything(cfg.seed)
    require_device(device)
    model, data = _model_and_data(plan, device, progress, model)
    trainer = Trainer(
        model,
        cfg,
        data,
        plan.out,
        device=device,
        resume=plan.resume,
        progress=progress,
        extra_modules=modules_fn(model) if modules_fn else None,
    )
    if step_factory is not None:
        trainer.step_fn = step_factory(trainer)
    if trainer.rank == 0 and not plan.resume:
        write_run_info(plan, data, trainer.env.heading_rule, trainer.amp_probe)
    t0 = time.time()
    summary = trainer.train()
    result = RunResult(
        plan.out, plan.stage, summary["iter"], summary["best"], round(time.time() - t0, 1), summary["finished_by"]
    )
    if trainer.rank == 0:
        print(_run_line(result, cfg), flush=True)
    return result


def _model_and_data(plan: RunPlan, device: str, progress: bool, model=None):
    """The model the run trains (``model``, else the plan's) and the data it reads, with the widths that model
    reads (``feature_widths``) and its tokenizer."""
    from ..data.feature_builder import resolve_features
    from .data import load_data

    cfg = plan.recipe
    paths = resolve_features(plan.data_root, plan.features.views, plan.features.objects, progress=progress)
    declared = model.config if model is not None else plan.model.config()
    source = None if model is not None else plan.model
    img_dim, obj_dim, changes = feature_widths(source, declared, paths, get_task(cfg.dataset).grounding)
    if plan.text_encoder:
        changes["text_encoder"] = plan.text_encoder  # recorded in its config.json, where from_pretrained finds it
    data = load_data(
        plan.data_root,
        cfg.dataset,
        [*cfg.train_splits, *cfg.val_splits],
        blind=cfg.blind,
        view_features=paths.views,
        object_features=paths.objects,
        img_feat_dim=img_dim,
        obj_feat_dim=obj_dim,
        tokenizer_path=plan.text_encoder or declared.text_encoder,
    )
    if plan.features.mix:
        mix_features(data, plan.features.mix, cfg, img_dim)
    if plan.resume:
        check_same_inputs(plan, data)
    if model is None:
        objects = data.objects.dim if data.objects is not None else 0
        model = build_model(plan.model, declared.replace(**changes), device, obj_feat_dim=objects)
    return model, data


def _prepare(plan: RunPlan) -> None:
    """The run folder made ready: what a killed save left behind repaired; a resumed run's checkpoint there, a new
    run's folder free of another run (the leftovers of a run killed before its first checkpoint cleared)."""
    from .checkpoint import recover_checkpoints
    from .rundir import launch_rank

    out = plan.out
    for note in recover_checkpoints(out) if launch_rank() == 0 else ():  # what a killed save left behind
        print(f"qad: note: {note}", file=sys.stderr, flush=True)
    if plan.resume:
        if not (out / "last").exists():
            raise ConfigError(f"--resume {out}: no last/ checkpoint there")
        return
    if (out / "last").exists():
        raise ConfigError(f"{out} already holds a run: pass --resume to continue it or choose another --out")
    if (out / "log.jsonl").exists() and launch_rank() == 0:  # a run killed before its first checkpoint
        import shutil

        (out / "log.jsonl").unlink()
        shutil.rmtree(out / "tb", ignore_errors=True)
        print(f"qad: note: {out}: a run stopped before its first checkpoint: its log is replaced", file=sys.stderr)


def _finished_before(plan: RunPlan) -> RunResult:
    """A resumed run that had finished: its result as its last/ records it (the checkpoint checked as a resume checks
    it: a damaged file, or one of an older parameter layout, is named), said in one line."""
    from .checkpoint import load_checkpoint
    from .rundir import launch_rank
    from .trainer import check_param_layout

    check_param_layout(plan.out / "last")
    state, _ = load_checkpoint(plan.out / "last", restore_rng=False)
    why = state.get("finished_by", "iters")  # a run older than the record: finished by its iterations
    result = RunResult(plan.out, plan.stage, int(state["iter"]), state.get("best"), 0.0, why, finished_before=True)
    if launch_rank() == 0:
        print(_run_line(result, plan.recipe), flush=True)
    return result


def _run_line(result: RunResult, cfg) -> str:
    """``train: 932 iterations in 6325 s; run in DIR; best at iter 750: SR 21.00 SPL 19.76 (val_unseen)``; a run
    found finished: ``train: 932 iterations, finished before (time_budget): nothing to train; run in DIR; ...``."""
    done = (
        f", finished before ({result.finished_by}): nothing to train"
        if result.finished_before
        else f" in {result.seconds:.0f} s"
    )
    msg = f"{result.stage}: {result.iter} iterations{done}; run in {result.out}"
    if result.best:
        m = result.best["metrics"]
        chosen = "val_unseen" if "val_unseen" in cfg.val_splits else cfg.val_splits[0]  # as the trainer chooses
        msg += f"; best at iter {result.best['iter']}: SR {m.get('sr', 0):.2f} SPL {m.get('spl', 0):.2f} ({chosen})"
    return msg


def require_device(device: str) -> None:
    """A ConfigError unless ``device`` is there: CUDA available (a CPU-only torch too), ``cuda:N`` among its
    devices (before, `qad predict --device cuda` on a machine without one was an AssertionError traceback)."""
    if not str(device).startswith("cuda"):
        return
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if count == 0:
        raise ConfigError(f"--device {device}: no CUDA device is available")
    index = str(device).partition(":")[2]
    if index and int(index) >= count:
        raise ConfigError(f"--device {device}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")


def load_run_model(run: str | Path, prefer: str | None = None, device: str = "cpu"):
    from ..models import Navigator

    require_device(device)
    return Navigator.from_pretrained(checkpoint_dir(run, prefer)).to(device).eval()


def run_model_and_data(
    run, split: str, data_root=None, checkpoint=None, device="cpu", view_features=None, object_features=None, model=None
):
    """A run's model (its checkpoint unless ``model`` is given), the data of ``split`` as the run recorded it (its
    data root, features and tokenizer; ``data_root`` and the feature files override) and its TrainConfig."""
    from ..data.root import resolve_data_root
    from .data import load_data

    run = Path(run)
    info_file = run / "run.json"
    info = read_run_record(info_file) if info_file.exists() else {}  # a damaged one refused, never read as {}
    cfg = TrainConfig.load(run / "train_config.json") if (run / "train_config.json").exists() else TrainConfig()
    if model is None:  # before the data root: a folder that is not a run is refused before the world is built
        model = load_run_model(run, checkpoint, device)
    data_root = (
        resolve_data_root(str(data_root)) if data_root else Path(info.get("data_root") or resolve_data_root(None))
    )
    files = FeatureFiles.of(view_features, object_features).over(FeatureFiles.recorded(info))
    mcfg = model.config
    data = load_data(
        data_root,
        cfg.dataset,
        [split],
        blind=cfg.blind,
        view_features=files.views,
        object_features=files.objects,
        img_feat_dim=mcfg.img_feat_dim,
        obj_feat_dim=mcfg.obj_feat_dim or mcfg.img_feat_dim,
        tokenizer_path=getattr(mcfg, "text_encoder", None),
    )
    return model, data, cfg


def slot_report(run, split: str = "val_unseen", episodes: int = 16, data_root=None, checkpoint=None, device="cpu"):
    """``qad.eval.slots.measure_slots`` of a run's checkpoint on the first ``episodes`` episodes of ``split``."""
    from ..agent.envs import env_for
    from ..eval.slots import measure_slots

    model, data, cfg = run_model_and_data(run, split, data_root, checkpoint, device)
    env = env_for(data, cfg.max_steps, model)
    return measure_slots(model, env, data.splits[split][:episodes], data.tokenizer)


def predict(
    run,
    split: str = "val_unseen",
    out=None,
    *,
    data_root=None,
    checkpoint: str | None = None,
    device: str = "cpu",
    view_features=None,
    object_features=None,
    sample: int | None = None,
    seed: int = 0,
    model=None,
    backend: str = "torch",
) -> tuple[dict, list]:
    """Greedy rollouts of a run's checkpoint (``checkpoint``: best or last; default best/, else last/) on ``split``,
    written to ``out`` in the dataset's submission form; returns (summary, predictions). ``data_root`` and the
    feature files default to those the run recorded; ``sample``: only that many episodes, drawn with ``seed``;
    ``model``: what drives the agent instead of the checkpoint (e.g. an ``OnnxNavigator``); ``backend``: the
    inference engine's (``agent.engine.BACKENDS``: torch, torchscript, onnxruntime, onnxruntime-int8; the same
    actions as eager but for INT8), or ``eager`` (the training loop's rollouts)."""
    from ..eval.evaluator import write_predictions
    from ..eval.rollouts import evaluate_split
    from .rundir import check_out_file

    check_out_file(out)  # before any rollout: a bad --out fails first, in one line
    if backend != "eager":  # an unknown backend, or onnxruntime missing: one line before any data is read
        from ..agent.engine import check_backend

        check_backend(backend)
    model, data, cfg = run_model_and_data(
        run, split, data_root, checkpoint, device, view_features, object_features, model
    )
    if sample is not None:
        episodes = data.splits[split]
        if not 0 < sample <= len(episodes):
            raise ConfigError(f"--sample {sample}: the {split} split has {len(episodes)} episodes")
        keep = np.sort(np.random.default_rng(seed).choice(len(episodes), sample, replace=False))
        data.splits[split] = [episodes[i] for i in keep]
    runner = None
    if backend != "eager":
        import torch

        from ..agent.engine import Engine, greedy_rollout

        model, runner = Engine(model, backend, threads=torch.get_num_threads()), greedy_rollout
    summary, _, preds = evaluate_split(model, data, split, max_steps=cfg.max_steps, runner=runner)
    write_predictions(out, preds, cfg.dataset)
    return summary, preds


def stage_done(run: Path) -> bool:
    """Whether the run in ``run`` has finished: its last/ says so (``"finished"``: its iterations done, its time
    budget spent or its plateau reached); a last/ older than that record, when it reached its configured iterations."""
    state = run / "last" / "trainer_state.json"
    if not state.exists():
        return False
    from .checkpoint import state_problem

    data = read_json(state)
    try:
        problem = state_problem(data)  # a damaged record is named, never read as finished (a stage skipped) or not
        if problem:
            raise DataError(state, problem)
        if "finished" in data:
            return data["finished"]
        return data["iter"] >= data["train_config"]["iters"]
    except (KeyError, TypeError) as exc:
        raise DataError(state, f"not a trainer state ({exc!r} missing)") from None


def distill(plan: DistillPlan, *, device: str = "cpu", progress: bool = True) -> DistillResult:
    """Both distillation stages of ``plan`` (``plan.plan_distill``) into ``out/pretrain`` (``plan.pretrain``; None
    skips it) and ``out/finetune`` (``plan.finetune``: its ``distill_*``/``ntd_*``/``use_ntd``/``use_kl`` fields
    choose the losses), the student a fresh model of ``plan.student``; ``best/`` at the top. The teacher's best/
    teaches fine-tuning, the pretraining teacher's (default: the same) pretraining. A stage that has finished is
    left as it is; one with a ``last/`` resumes. The whole of ``out`` is locked for both (each stage locks its own
    folder too)."""
    from .rundir import run_directory

    with run_directory(plan.out, kind="distill"):
        return _distill(plan, device, progress)


def distill_student(
    out,
    teacher_run,
    student_cfg="student-small",
    train_cfg: TrainConfig | None = None,
    pretrain_cfg: TrainConfig | None = None,
    *,
    options: dict | None = None,
    pretrain_teacher=None,
    data_root=None,
    resume: bool = False,
    view_features=None,
    object_features=None,
    text_encoder=None,
    train_on_val: bool = False,
    device: str = "cpu",
    progress: bool = True,
) -> DistillResult:
    """``distill`` of the plan these arguments give (``plan.plan_distill``'s): ``from qad import distill``."""
    if train_cfg is None:
        raise ConfigError(f"{out}: a distillation needs its fine-tuning stage's training config")
    plan = plan_distill(
        out,
        teacher_run,
        student_cfg,
        train_cfg,
        pretrain_cfg,
        options=options,
        pretrain_teacher=pretrain_teacher,
        data_root=data_root,
        resume=resume,
        view_features=view_features,
        object_features=object_features,
        text_encoder=text_encoder,
        train_on_val=train_on_val,
    )
    return distill(plan, device=device, progress=progress)


def _check_teachers(plan: DistillPlan, teachers) -> None:
    """Teacher and student read the same token ids (their text encoders share one tokenizer folder) and the same
    states (one heading rule: the teacher scores the student's)."""
    from ..data.text import resolve_encoder_dir

    student = plan.student.config()
    rules = {teacher.config.heading_rule for teacher in teachers}
    if len(rules) > 1:  # before, each half of the advice led to the other refusal
        raise ConfigError(
            f"--teacher {plan.teacher} learnt under the {teachers[0].config.heading_rule!r} heading rule and "
            f"--pretrain-teacher {plan.pretrain_teacher} under {teachers[-1].config.heading_rule!r}: one student "
            "follows both teachers' states; choose teachers of one heading rule"
        )
    for teacher in teachers:
        if teacher.config.heading_rule != student.heading_rule:
            raise ConfigError(
                f"the teacher learnt under the {teacher.config.heading_rule!r} heading rule and the student's config "
                f"has {student.heading_rule!r}: give the student a config with heading_rule "
                f"{teacher.config.heading_rule!r} (it follows the teacher's states)"
            )
    mine = resolve_encoder_dir(plan.text_encoder or student.text_encoder).resolve()
    for teacher in teachers:
        theirs = resolve_encoder_dir(teacher.config.text_encoder).resolve()
        if theirs != mine:
            raise ConfigError(
                f"the teacher's text encoder ({theirs}) and the student's ({mine}) differ: they must "
                f"read the same token ids (give the student --text-encoder {theirs})"
            )
    from ..data.feature_builder import resolve_features
    from ..data.features import first_width
    from .distill import teacher_mismatch

    uses = [(plan.teacher, teachers[0], plan.finetune.ntd_branches if plan.finetune.use_ntd else ())]
    if plan.pretrain is not None:  # pretraining always distils by NTD
        uses.append((plan.pretrain_teacher or plan.teacher, teachers[-1], plan.pretrain.ntd_branches))
    grounding = get_task(plan.finetune.dataset).grounding
    paths = resolve_features(plan.data_root, plan.features.views, plan.features.objects, progress=False)
    views, objects, _ = feature_widths(plan.student, student, paths, grounding)  # what the student will read
    if objects is None and grounding and paths.objects is not None:
        objects = first_width(paths.objects, True)  # a fresh student reads the object file's width
    for name, teacher, branches in uses:  # before any stage starts: refused then, nothing is left half-made
        problem = teacher_mismatch(teacher.config, student, branches, views, objects if grounding else None)
        if problem:
            raise ConfigError(f"--teacher {name}: {problem}")


def _same_teachers(plan: DistillPlan, stages=("pretrain", "finetune")) -> tuple[dict, bool]:
    """The record of ``plan``'s teachers (their checkpoints and the sha256 of their weights), checked against
    ``teachers.json`` where a distillation recorded one: another teacher, or the same one trained further since
    (its best/ moved) for one of ``stages``, is refused, never mixed into the student. Whether the record there
    predates the digests."""
    from ..paths import file_sha256
    from .rundir import same_record

    fin = teacher_checkpoint(plan.teacher)
    pre = checkpoint_dir(plan.pretrain_teacher) if plan.pretrain_teacher else fin
    digests = {path: file_sha256(path / "model.safetensors") for path in {pre, fin}}
    teachers: dict[str, Any] = {"pretrain": str(pre.absolute()), "finetune": str(fin.absolute())}
    teachers["sha256"] = {"pretrain": digests[pre], "finetune": digests[fin]}
    record = plan.out / "teachers.json"
    saved = read_json(record) if record.is_file() else None
    older = isinstance(saved, dict) and "sha256" not in saved
    if older:  # never a silent pass: the check below cannot be made for a record without digests
        print(
            f"qad: note: {record} predates the teachers' weight digests: the teachers' weights are not checked "
            "against those that began this distillation",
            file=sys.stderr,
            flush=True,
        )
    same_record(record, teachers, "distillation", ignore=("sha256",))
    if isinstance(saved, dict) and not older:
        recorded = saved["sha256"]
        for stage in stages:
            want = recorded.get(stage) if isinstance(recorded, dict) else None
            if not isinstance(want, str):
                raise DataError(record, f"sha256 records no digest of the {stage} teacher (a damaged record)")
            if want != teachers["sha256"][stage]:
                raise ConfigError(
                    f"--teacher {teachers[stage]}: its weights are not those this distillation recorded for its "
                    f"{stage} stage (sha256 {teachers['sha256'][stage][:12]}, {record} records {want[:12]}): the "
                    "teacher was trained further or replaced since; put that checkpoint back or choose another --out"
                )
    return teachers, older


def _record_distillation(plan: DistillPlan) -> None:
    """Write (or check) ``teachers.json`` and ``distill_config.json``: a distillation re-entered with other
    settings is refused, never skipped with new records."""
    from .rundir import TRAINED, same_record

    out = plan.out
    teachers, older = _same_teachers(plan)
    same_record(out / "distill_config.json", plan.options, "distillation")
    for name, cfg in (("pretrain", plan.pretrain), ("finetune", plan.finetune)):
        if cfg is not None:
            same_record(out / name / "train_config.json", cfg.to_dict(), f"distillation {name} stage", only=TRAINED)
    atomic_write_text(out / "distill_config.json", json.dumps(plan.options, indent=1))  # the options given
    if not older:  # an older record is kept as it was: the digests of today's teachers are not what taught it
        atomic_write_text(out / "teachers.json", json.dumps(teachers, indent=1))
    stages = distill_stages_record(plan.student.name, plan.finetune, plan.pretrain)  # what --resume plans from
    atomic_write_text(out / DISTILL_STAGES, json.dumps(stages, indent=1))


def _distill(plan: DistillPlan, device: str, progress: bool) -> DistillResult:
    from .checkpoint import recover_checkpoints
    from .stages import distill_step_factory, freeze, pretrain_modules, pretrain_step_factory, projection_for

    out = plan.out
    for note in recover_checkpoints(out):
        print(f"qad: note: {note}", file=sys.stderr, flush=True)
    teacher = freeze(load_run_model(teacher_checkpoint(plan.teacher), None, device))
    # the paper distils pretraining from the pretrained teacher and fine-tuning from the fine-tuned one
    pre_teacher = freeze(load_run_model(plan.pretrain_teacher, None, device)) if plan.pretrain_teacher else teacher
    if not plan.resume:
        _check_teachers(plan, [teacher, pre_teacher])
    out.mkdir(parents=True, exist_ok=True)
    if not plan.resume:
        _record_distillation(plan)
    else:  # a resume goes on with the teachers that began the stages still to run
        _same_teachers(plan, [name for name in ("pretrain", "finetune") if not stage_done(out / name)])
    results = {}
    if plan.pretrain is not None and not stage_done(out / "pretrain"):
        results["pretrain"] = run(
            plan.stage("pretrain"),
            device=device,
            progress=progress,
            step_factory=pretrain_step_factory(pre_teacher),
            modules_fn=lambda m: pretrain_modules(m, pre_teacher),
        )
    if not stage_done(out / "finetune"):
        results["finetune"] = run(
            plan.stage("finetune"),
            device=device,
            progress=progress,
            step_factory=distill_step_factory(teacher),
            modules_fn=lambda m: projection_for(m, teacher),
        )
    if not results and _published(out, out / "finetune"):
        # before, a resume of a finished distillation printed nothing and published best/ again, copying the
        # stage's run.json over the distillation's as it was then (a damaged one with exit 0)
        print(f"distill: both stages finished before: nothing to train; run in {out}", flush=True)
        return DistillResult(out, results, out / "best")
    _publish_student(out, out / "finetune")
    return DistillResult(out, results, out / "best")


def _published(out: Path, fin: Path) -> bool:
    """Whether the distillation's ``best/`` already holds the fine-tuned student's weights (its sha256)."""
    mine = out / "best" / "model.safetensors"
    return mine.is_file() and file_sha256(mine) == file_sha256(checkpoint_dir(fin) / "model.safetensors")


def _publish_student(out: Path, fin: Path) -> None:
    """The fine-tuned student's checkpoint as the distillation's ``best/``, its records beside it."""
    import shutil

    from .checkpoint import publish

    src = checkpoint_dir(fin)
    stale = out / ".best.tmp"  # the copy of the pre-symlink scheme
    if stale.exists():
        shutil.rmtree(stale)
    publish(out / "best", lambda folder: shutil.copytree(src, folder, copy_function=link_or_copy, dirs_exist_ok=True))
    if (fin / "train_config.json").exists():
        shutil.copy(fin / "train_config.json", out / "train_config.json")
    shutil.copy(fin / "run.json", out / "run.json")
