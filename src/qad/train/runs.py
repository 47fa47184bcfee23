"""Runs, the library's API under the command line: ``run`` (one training stage), ``distill`` (both distillation
stages), ``predict`` (a run's predictions on a split). Typed configs in (``TrainConfig``, a model preset name,
config file or ``NavigatorConfig``); ``qad.commands`` alone turns flags into them."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import ConfigError
from ..models.io import run_checkpoint
from ..paths import atomic_write_text, link_or_copy, read_json
from .config import TrainConfig
from .tasks import get_task


def model_config(spec):
    """A preset name, a model config JSON file, or a NavigatorConfig itself."""
    from ..models import NavigatorConfig, get_config

    if isinstance(spec, NavigatorConfig):
        return spec
    spec = str(spec)
    if spec.endswith(".json") or Path(spec).is_file():
        return NavigatorConfig.from_json_file(spec)
    return get_config(spec)


def checkpoint_dir(run: str | Path, prefer: str | None = None) -> Path:
    """The checkpoint folder of a run: ``prefer`` (``best`` or ``last``) exactly when named — a missing one is
    an error naming those that exist, never the other silently — else ``best/``, else ``last/``, else the
    folder itself when it is a checkpoint."""
    run = Path(run)
    names = [name for name in ("best", "last") if (run / name / "model.safetensors").exists()]
    if prefer is not None:
        if prefer not in ("best", "last"):
            raise ConfigError(f"checkpoint {prefer!r}: expected best or last")
        if prefer in names:
            return run / prefer
        has = (
            f"it has {names[0]}/"
            if names
            else (
                "it is a checkpoint folder itself: name no checkpoint"
                if (run / "model.safetensors").exists()
                else "it has no checkpoint"
            )
        )
        raise ConfigError(f"{run}: no {prefer}/ checkpoint ({prefer}/model.safetensors); {has}")
    found = run_checkpoint(run)
    if found != run or (run / "model.safetensors").exists():
        return found
    raise ConfigError(f"{run}: no checkpoint (best/ or last/ with model.safetensors)")


def run_feature_files(
    view_features=None, object_features=None, info: dict | None = None
) -> tuple[Path | None, Path | None]:
    """The feature files given (a file, or an augmentation's list of them), else those a run recorded in its
    run.json (``info``), else None (the data root's own)."""
    info = info or {}
    out = []
    for value, key in ((view_features, "view_features"), (object_features, "object_features")):
        value = value or info.get(key)
        if isinstance(value, (list, tuple)):  # an augmentation's files: validation and prediction read the first
            value = value[0]
        out.append(Path(value) if value else None)
    return out[0], out[1]


def feature_mix_files(view_features=None, info: dict | None = None) -> list[Path]:
    """The view-feature files of an augmentation (two or more ``view_features``, else run.json's
    ``view_feature_mix``); [] for none."""
    given = view_features
    files = given if isinstance(given, (list, tuple)) else (info or {}).get("view_feature_mix") or []
    return [Path(f) for f in files] if len(files) > 1 else []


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


def _config_states(spec, name: str) -> bool:
    """Whether a model config file (not a preset, not a NavigatorConfig) sets ``name`` itself."""
    if not isinstance(spec, (str, Path)):
        return False
    spec = str(spec)
    if not spec or not (spec.endswith(".json") or Path(spec).is_file()):
        return False
    try:
        return name in json.loads(Path(spec).read_text())
    except (OSError, ValueError):
        return False


def feature_widths(
    spec, out: Path, paths, grounding: bool, model=None, init=None, resume: bool = False
) -> tuple[int, int | None, dict]:
    """The widths the run's model reads: (img_feat_dim, obj_feat_dim or None for the file's width, the
    changes a fresh model's config (``spec``) takes). A trained model (``resume``, ``init``, ``model``) keeps its
    widths; a fresh one takes the view file's width unless its config file states img_feat_dim, except
    that a file ``img_feat_dim + 1000`` wide (DUET's features + logits) is read as ``img_feat_dim``."""
    from ..data.features import LOGITS, first_width, note
    from ..models import NavigatorConfig

    if model is not None or resume or init:
        cfg = (
            model.config
            if model is not None
            else NavigatorConfig.from_json_file((out / "last" if resume else checkpoint_dir(init)) / "config.json")
        )
        return cfg.img_feat_dim, cfg.obj_feat_dim or cfg.img_feat_dim, {}
    cfg, changes = model_config(spec), {}
    img = cfg.img_feat_dim
    width = first_width(paths.views)
    if not _config_states(spec, "img_feat_dim") and width not in (None, img, img + LOGITS):
        note(
            f"{paths.views}: view features {width} wide: the new model reads all {width} columns "
            f"(img_feat_dim {width}; {_spec_name(spec)} has {img})"
        )
        img = changes["img_feat_dim"] = width
    obj = cfg.obj_feat_dim or None
    if obj is None and grounding and paths.objects is not None and first_width(paths.objects, True) == img + LOGITS:
        obj = img
    return img, obj, changes


def _spec_name(spec) -> str | None:
    """How run.json and messages name a model config: the preset name or file as given (None for an object)."""
    return str(spec) if isinstance(spec, (str, Path)) else None


def run_text_encoder(
    text_encoder, spec, out: Path, model=None, changes: dict | None = None, init=None, resume: bool = False
) -> str | None:
    """The text encoder (and tokenizer) folder of a run: ``text_encoder`` (a folder) for a fresh model (recorded, as
    an absolute path, in ``changes`` and so in its config.json, where ``from_pretrained`` finds it), else the
    model's own config's (None: the packaged MiniLM)."""
    from ..data.text import resolve_encoder_dir
    from ..models import NavigatorConfig

    given = text_encoder
    if given:
        if model is not None or resume or init:
            raise ConfigError(
                "--text-encoder builds a fresh model's text encoder: a run continued or started "
                "from another (--resume, --init) keeps its own"
            )
        path = str(resolve_encoder_dir(given).resolve())
        if changes is not None:
            changes["text_encoder"] = path
        return path
    if model is not None:
        return model.config.text_encoder
    if resume or init:
        folder = out / "last" if resume else checkpoint_dir(init)
        return NavigatorConfig.from_json_file(folder / "config.json").text_encoder
    return model_config(spec).text_encoder


def build_model(
    spec, out: Path, device: str, obj_feat_dim: int = 0, changes: dict | None = None, init=None, resume: bool = False
):
    """The model a run starts from: ``out/last`` (``resume``), ``init``'s weights, or a fresh one of ``spec``
    (with ``changes``, and an object projection of width ``obj_feat_dim`` for goal-oriented data)."""
    from ..models import Navigator

    if resume:
        return Navigator.from_pretrained(out / "last").to(device)
    if init:
        src = checkpoint_dir(init)
        model = Navigator.from_pretrained(src)
        return model.to(device)
    cfg = model_config(spec).replace(**(changes or {}))
    if obj_feat_dim and not cfg.obj_feat_dim:
        cfg = cfg.replace(obj_feat_dim=obj_feat_dim)
    return Navigator(cfg).to(device)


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


def write_run_info(
    out: Path, stage: str, data_root: Path, dataset: str, config=None, init=None, data=None, warnings=()
) -> None:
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
        "stage": stage,
        "data_root": str(data_root.resolve()),
        "dataset": dataset,
        "config": _spec_name(config),
        "init": None if init is None else str(init),
        **(used_feature_files(data) if data is not None else {}),
        **mix,
        **({"warnings": list(warnings)} if warnings else {}),
        "command": " ".join(sys.argv),
        "started": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    atomic_write_text(out / "run.json", json.dumps(info, indent=1))


DEFAULT_MODEL = "teacher-small"


def run(
    out,
    train_cfg: TrainConfig | None = None,
    model_cfg=None,
    data_root=None,
    *,
    init=None,
    resume: bool = False,
    view_features=None,
    object_features=None,
    text_encoder=None,
    device: str = "cpu",
    progress: bool = True,
    stage: str = "train",
    step_factory=None,
    modules_fn=None,
    model=None,
) -> dict:
    """Run one training stage into ``out`` and return the trainer's summary.

    ``train_cfg``: the stage's ``TrainConfig`` (``qad.train.config.make_train_config`` builds one from a recipe; on
    ``resume`` the run's saved one continues and this is not read). ``model_cfg``: a model preset name, a model config
    JSON file or a ``NavigatorConfig`` for a fresh model (default ``teacher-small``); ``init``: a run whose weights
    and model config the run starts from instead; ``model``: a built model to train instead of either.
    ``data_root``: a dataset root (None: the built-in world; on ``resume`` the recorded one). ``view_features``: a
    file, or several (an augmentation: each training episode reads one); ``object_features``: a file (default: the
    root's own, or those the run recorded). ``text_encoder``: a local BERT-family folder for a fresh model.
    ``step_factory(trainer) -> step_fn`` selects the stage's losses, ``modules_fn(model) -> {name: module}`` adds
    trained modules (heads, projections). The directory is checked writable and locked first
    (``rundir.run_directory``); SIGTERM ends the run like SIGINT."""
    from .rundir import run_directory

    if resume and not Path(out).is_dir():
        raise ConfigError(f"--resume {out}: no such run directory")
    if model_cfg is None and init is None and not resume and model is None:
        model_cfg = DEFAULT_MODEL
    with run_directory(out, kind="train"):
        return _run(
            Path(out),
            train_cfg,
            model_cfg,
            data_root,
            init=init,
            resume=resume,
            view_features=view_features,
            object_features=object_features,
            text_encoder=text_encoder,
            device=device,
            progress=progress,
            stage=stage,
            step_factory=step_factory,
            modules_fn=modules_fn,
            model=model,
        )


def _run(
    out: Path,
    cfg,
    spec,
    data_root,
    *,
    init,
    resume,
    view_features,
    object_features,
    text_encoder,
    device,
    progress,
    stage,
    step_factory,
    modules_fn,
    model,
) -> dict:
    from .data import load_data
    from .trainer import Trainer, seed_everything

    cfg, info, data_root = _run_start(out, cfg, data_root, resume)
    seed_everything(cfg.seed)
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is available")
    from ..data.feature_builder import resolve_features

    views, objects = run_feature_files(view_features, object_features, info)
    paths = resolve_features(data_root, views, objects, progress=progress)
    img_dim, obj_dim, changes = feature_widths(spec, out, paths, get_task(cfg.dataset).grounding, model, init, resume)
    encoder = run_text_encoder(text_encoder, spec, out, model, changes, init, resume)
    data = load_data(
        data_root,
        cfg.dataset,
        [*cfg.train_splits, *cfg.val_splits],
        blind=cfg.blind,
        view_features=paths.views,
        object_features=paths.objects,
        img_feat_dim=img_dim,
        obj_feat_dim=obj_dim,
        tokenizer_path=encoder,
    )
    mix = feature_mix_files(view_features, info)
    if mix:
        mix_features(data, mix, cfg, img_dim)
    if resume:
        from ..models import Navigator

        model = Navigator.from_pretrained(out / "last").to(device)
    elif model is None:
        model = build_model(
            spec,
            out,
            device,
            obj_feat_dim=data.objects.dim if data.objects is not None else 0,
            changes=changes,
            init=init,
        )
    trainer = Trainer(
        model,
        cfg,
        data,
        out,
        device=device,
        resume=resume,
        progress=progress,
        extra_modules=modules_fn(model) if modules_fn else None,
    )
    if step_factory is not None:
        trainer.step_fn = step_factory(trainer)
    if trainer.rank == 0 and not resume:
        _write_new_run_info(out, stage, data_root, cfg, spec, init, data)
    t0 = time.time()
    summary = trainer.train()
    summary["seconds"] = round(time.time() - t0, 1)
    if trainer.rank == 0:
        print(_run_line(stage, out, cfg, summary), flush=True)
    return summary


def _write_new_run_info(out: Path, stage: str, data_root: Path, cfg, spec, init, data) -> None:
    """A new run's run.json, warning when it trains on a split that validates it."""
    from ..data.annotations import split_problems

    on_val = split_problems(data_root, cfg.dataset, cfg.train_splits, cfg.val_splits)[1]
    warnings = [f"trains on {entry}: its scores are not held out" for entry in on_val]
    write_run_info(out, stage, data_root, cfg.dataset, spec, init, data, warnings)


def _run_start(out: Path, cfg, data_root, resume: bool) -> tuple[TrainConfig, dict, Path]:
    """A run's training config, its run.json (on resume) and data root: a resumed run's own, a new run's given;
    what a killed save left behind repaired, a new run's leftovers of a run killed before its first checkpoint
    cleared."""
    from ..data.root import resolve_data_root
    from .checkpoint import recover_checkpoints
    from .rundir import launch_rank

    for note in recover_checkpoints(out) if launch_rank() == 0 else ():  # what a killed save left behind
        print(f"qad: note: {note}", file=sys.stderr, flush=True)
    if resume:
        if not (out / "train_config.json").exists():
            raise ConfigError(f"--resume {out}: no train_config.json there")
        if not (out / "last").exists():
            raise ConfigError(f"--resume {out}: no last/ checkpoint there")
        info = json.loads((out / "run.json").read_text())
        return TrainConfig.load(out / "train_config.json"), info, Path(info["data_root"])
    if cfg is None:
        raise ConfigError(f"{out}: a new run needs its training config")
    data_root = resolve_data_root(None if data_root is None else str(data_root))
    if (out / "last").exists():
        raise ConfigError(f"{out} already holds a run: pass --resume to continue it or choose another --out")
    if (out / "log.jsonl").exists() and launch_rank() == 0:  # a run killed before its first checkpoint
        import shutil

        (out / "log.jsonl").unlink()
        shutil.rmtree(out / "tb", ignore_errors=True)
        print(f"qad: note: {out}: a run stopped before its first checkpoint: its log is replaced", file=sys.stderr)
    return cfg, {}, data_root


def _run_line(stage: str, out: Path, cfg, summary: dict) -> str:
    """``train: 932 iterations in 6325 s; run in DIR; best at iter 750: SR 21.00 SPL 19.76 (val_unseen)``."""
    best = summary["best"]
    msg = f"{stage}: {summary['iter']} iterations in {summary['seconds']:.0f} s; run in {out}"
    if best:
        m = best["metrics"]
        chosen = "val_unseen" if "val_unseen" in cfg.val_splits else cfg.val_splits[0]  # as the trainer chooses
        msg += f"; best at iter {best['iter']}: SR {m.get('sr', 0):.2f} SPL {m.get('spl', 0):.2f} ({chosen})"
    return msg


def load_run_model(run: str | Path, prefer: str | None = None, device: str = "cpu"):
    from ..models import Navigator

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
    info = read_json(info_file) if info_file.exists() else {}
    info = info if isinstance(info, dict) else {}
    data_root = (
        resolve_data_root(str(data_root)) if data_root else Path(info.get("data_root") or resolve_data_root(None))
    )
    cfg = TrainConfig.load(run / "train_config.json") if (run / "train_config.json").exists() else TrainConfig()
    if model is None:
        model = load_run_model(run, checkpoint, device)
    views, objects = run_feature_files(view_features, object_features, info)
    mcfg = model.config
    data = load_data(
        data_root,
        cfg.dataset,
        [split],
        blind=cfg.blind,
        view_features=views,
        object_features=objects,
        img_feat_dim=mcfg.img_feat_dim,
        obj_feat_dim=mcfg.obj_feat_dim or mcfg.img_feat_dim,
        tokenizer_path=getattr(mcfg, "text_encoder", None),
    )
    return model, data, cfg


def slot_report(run, split: str = "val_unseen", episodes: int = 16, data_root=None, checkpoint=None, device="cpu"):
    """``qad.eval.slots.measure_slots`` of a run's checkpoint on the first ``episodes`` episodes of ``split``."""
    from ..env.env import NavEnv
    from ..eval.slots import measure_slots

    model, data, cfg = run_model_and_data(run, split, data_root, checkpoint, device)
    env = NavEnv(data.graphs, data.features, max_steps=cfg.max_steps, objects=data.objects)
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
    """Whether a run's last/ checkpoint has reached its configured iterations."""
    state = run / "last" / "trainer_state.json"
    if not state.exists():
        return False
    data = read_json(state)
    try:
        return data["iter"] >= data["train_config"]["iters"]
    except (KeyError, TypeError) as exc:
        from ..errors import DataError

        raise DataError(state, f"not a trainer state ({exc!r} missing)") from None


def distill(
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
    device: str = "cpu",
    progress: bool = True,
) -> dict:
    """Both distillation stages into ``out/pretrain`` (``pretrain_cfg``; None skips it) and ``out/finetune``
    (``train_cfg``: its ``distill_*``/``ntd_*``/``use_ntd``/``use_kl`` fields choose the losses), the student a fresh
    ``student_cfg`` model; ``best/`` at the top. ``teacher_run``'s best/ teaches fine-tuning, ``pretrain_teacher``
    (default: the same) pretraining. ``options``: the training options as given (a recipe and the distillation
    options), recorded in ``distill_config.json``. ``resume``: go on with a stopped distillation (its records stay);
    each stage resumes where its ``last/`` exists. The whole of ``out`` is locked for both (each stage locks its own
    folder too); the other arguments are ``run``'s."""
    from .rundir import run_directory

    with run_directory(out, kind="distill"):
        return _distill(
            Path(out),
            teacher_run,
            student_cfg,
            train_cfg,
            pretrain_cfg,
            options or {},
            pretrain_teacher,
            data_root,
            resume,
            view_features,
            object_features,
            text_encoder,
            device,
            progress,
        )


def _check_same_tokenizer(text_encoder, student_cfg, teachers) -> None:
    """Teacher and student read the same token ids: their text encoders must share one tokenizer folder."""
    from ..data.text import resolve_encoder_dir

    student = text_encoder or model_config(student_cfg).text_encoder
    mine = resolve_encoder_dir(student).resolve()
    for teacher in teachers:
        theirs = resolve_encoder_dir(teacher.config.text_encoder).resolve()
        if theirs != mine:
            raise ConfigError(
                f"the teacher's text encoder ({theirs}) and the student's ({mine}) differ: they must "
                f"read the same token ids (give the student --text-encoder {theirs})"
            )


def _record_distillation(out: Path, teacher_run, pre_spec, options: dict, stage_cfgs: dict) -> None:
    """Write (or check) ``teachers.json`` and ``distill_config.json``: a distillation re-entered with other
    settings is refused, never skipped with new records (issue 34)."""
    from .rundir import TRAINED, same_record

    teachers = {
        "pretrain": str(checkpoint_dir(pre_spec or teacher_run, None if pre_spec else "best").absolute()),
        "finetune": str(checkpoint_dir(teacher_run, "best").absolute()),
    }
    same_record(out / "teachers.json", teachers, "distillation")
    same_record(out / "distill_config.json", options, "distillation")
    for name, cfg in stage_cfgs.items():
        if cfg is not None:
            same_record(out / name / "train_config.json", cfg.to_dict(), f"distillation {name} stage", only=TRAINED)
    atomic_write_text(out / "distill_config.json", json.dumps(options, indent=1))  # the options given
    atomic_write_text(out / "teachers.json", json.dumps(teachers, indent=1))


def _distill(
    out: Path,
    teacher_run,
    student_cfg,
    train_cfg,
    pretrain_cfg,
    options,
    pre_spec,
    data_root,
    resume,
    view_features,
    object_features,
    text_encoder,
    device,
    progress,
) -> dict:
    from .checkpoint import recover_checkpoints
    from .stages import distill_step_factory, freeze, pretrain_modules, pretrain_step_factory, projection_for

    for note in recover_checkpoints(out):
        print(f"qad: note: {note}", file=sys.stderr, flush=True)
    teacher = freeze(load_run_model(teacher_run, "best", device))
    # the paper distils pretraining from the pretrained teacher and fine-tuning from the fine-tuned one
    pre_teacher = freeze(load_run_model(pre_spec, None, device)) if pre_spec else teacher
    if not resume:
        _check_same_tokenizer(text_encoder, student_cfg, [teacher, pre_teacher])
    TrainConfig.from_dict(options, "distill options")
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        _record_distillation(out, teacher_run, pre_spec, options, {"pretrain": pretrain_cfg, "finetune": train_cfg})

    def stage(name: str, cfg, init, **kw):
        return run(
            out / name,
            cfg,
            student_cfg,
            data_root,
            init=init,
            resume=(out / name / "last").exists(),
            view_features=view_features,
            object_features=object_features,
            text_encoder=text_encoder,
            device=device,
            progress=progress,
            **kw,
        )

    summaries = {}
    init = None
    if pretrain_cfg is not None:
        pre = out / "pretrain"
        if not stage_done(pre):
            summaries["pretrain"] = stage(
                "pretrain",
                pretrain_cfg,
                None,
                stage="distill-pretrain",
                step_factory=pretrain_step_factory(pre_teacher),
                modules_fn=lambda m: pretrain_modules(m, pre_teacher),
            )
        init = str(pre)
    fin = out / "finetune"
    if not stage_done(fin):
        summaries["finetune"] = stage(
            "finetune",
            train_cfg,
            init,
            stage="distill",
            step_factory=distill_step_factory(teacher),
            modules_fn=lambda m: projection_for(m, teacher),
        )
    _publish_student(out, fin)
    return summaries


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
