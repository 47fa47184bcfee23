"""From command-line arguments to runs: build configs and models, load data, train, predict."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError
from ..paths import atomic_write_text, link_or_copy, read_json
from .config import TrainConfig, parse_task_mix, train_options
from .tasks import get_task


def model_config(spec: str):
    """A preset name or a model config JSON file."""
    from ..models import NavigatorConfig, get_config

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
        has = f"it has {names[0]}/" if names else (
            "it is a checkpoint folder itself: name no checkpoint" if (run / "model.safetensors").exists()
            else "it has no checkpoint")
        raise ConfigError(f"{run}: no {prefer}/ checkpoint ({prefer}/model.safetensors); {has}")
    if names:
        return run / names[0]
    if (run / "model.safetensors").exists():
        return run
    raise ConfigError(f"{run}: no checkpoint (best/ or last/ with model.safetensors)")


def train_config_from_args(args, stage: str) -> TrainConfig:
    out = Path(args.out)
    if args.resume:
        if not (out / "train_config.json").exists():
            raise ConfigError(f"--resume {out}: no train_config.json there")
        return TrainConfig.load(out / "train_config.json")
    base = train_options(args.train_config)
    if base.get("dataset", args.dataset) != args.dataset:   # a recipe made for one dataset (the paper's)
        raise ConfigError(f"--train-config {args.train_config} is the {base['dataset']} recipe: pass --dataset "
                          f"{base['dataset']}")
    task = get_task(args.dataset)
    base.setdefault("max_steps", task.max_steps)
    base.setdefault("pretrain_tasks", {name: 1.0 for name in task.pretrain_tasks})
    # --iters given on the command line wins; left at its default, a recipe's own iters (the paper's 100k) stand
    iters = base["iters"] if "iters" in base and not getattr(args, "iters_given", True) else args.iters
    base.update(dataset=args.dataset, iters=iters, seed=args.seed)
    for flag, key in (("batch_size", "batch_size"), ("lr", "lr"), ("val_every", "val_every"),
                      ("val_max_episodes", "val_max_episodes")):
        if getattr(args, flag, None) is not None:
            base[key] = getattr(args, flag)
    if getattr(args, "time_budget", None):
        base["time_budget_s"] = args.time_budget * 60
    if getattr(args, "fit_schedule", False):
        if not getattr(args, "time_budget", None):
            raise ConfigError("--fit-schedule fits the schedule to --time-budget: give both")
        base["fit_schedule"] = True
    if getattr(args, "alg", None):
        base["train_alg"] = args.alg
    if args.blind:
        base["blind"] = True
    if getattr(args, "tasks", None):
        base["pretrain_tasks"] = parse_task_mix(args.tasks)
    if getattr(args, "train_splits", None):
        from .data import is_split_file

        base["train_splits"] = [str(Path(s).resolve()) if is_split_file(s) else s for s in args.train_splits]
    return TrainConfig.from_dict(base, "command line")


def run_feature_files(args, info: dict | None = None) -> tuple[Path | None, Path | None]:
    """The feature files a command names (``--view-features``/``--object-features``), else those a run
    recorded in its run.json (``info``), else None (the data root's own)."""
    info = info or {}
    out = []
    for flag, key in (("view_features", "view_features"), ("object_features", "object_features")):
        value = getattr(args, flag, None) or info.get(key)
        if isinstance(value, (list, tuple)):   # an augmentation's files: validation and prediction read the first
            value = value[0]
        out.append(Path(value) if value else None)
    return out[0], out[1]


def feature_mix_files(args, info: dict | None = None) -> list[Path]:
    """The view-feature files of an augmentation (two or more ``--view-features``, else run.json's
    ``view_feature_mix``); [] for none."""
    given = getattr(args, "view_features", None)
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


def _config_states(spec: str | None, name: str) -> bool:
    """Whether a model config file (not a preset) sets ``name`` itself."""
    if not spec or not (spec.endswith(".json") or Path(spec).is_file()):
        return False
    try:
        return name in json.loads(Path(spec).read_text())
    except (OSError, ValueError):
        return False


def feature_widths(args, out: Path, paths, grounding: bool, model=None) -> tuple[int, int | None, dict]:
    """The widths the run's model reads: (img_feat_dim, obj_feat_dim or None for the file's width, the
    changes a fresh model's config takes). A trained model (``--resume``, ``--init``, ``model``) keeps its
    widths; a fresh one takes the view file's width unless its config file states img_feat_dim, except
    that a file ``img_feat_dim + 1000`` wide (DUET's features + logits) is read as ``img_feat_dim``."""
    from ..data.features import LOGITS, first_width, note
    from ..models import NavigatorConfig

    if model is not None or args.resume or args.init:
        cfg = model.config if model is not None else NavigatorConfig.from_json_file(
            (out / "last" if args.resume else checkpoint_dir(args.init)) / "config.json")
        return cfg.img_feat_dim, cfg.obj_feat_dim or cfg.img_feat_dim, {}
    cfg, changes = model_config(args.config), {}
    img = cfg.img_feat_dim
    width = first_width(paths.views)
    if not _config_states(args.config, "img_feat_dim") and width not in (None, img, img + LOGITS):
        note(f"{paths.views}: view features {width} wide: the new model reads all {width} columns "
             f"(img_feat_dim {width}; {args.config} has {img})")
        img = changes["img_feat_dim"] = width
    obj = cfg.obj_feat_dim or None
    if obj is None and grounding and paths.objects is not None and first_width(paths.objects, True) == img + LOGITS:
        obj = img
    return img, obj, changes


def run_text_encoder(args, out: Path, model=None, changes: dict | None = None) -> str | None:
    """The text encoder (and tokenizer) folder of a run: ``--text-encoder DIR`` for a fresh model (recorded, as
    an absolute path, in ``changes`` and so in its config.json, where ``from_pretrained`` finds it), else the
    model's own config's (None: the packaged MiniLM)."""
    from ..data.text import resolve_encoder_dir
    from ..models import NavigatorConfig

    given = getattr(args, "text_encoder", None)
    if given:
        if model is not None or args.resume or args.init:
            raise ConfigError("--text-encoder builds a fresh model's text encoder: a run continued or started "
                              "from another (--resume, --init) keeps its own")
        path = str(resolve_encoder_dir(given).resolve())
        if changes is not None:
            changes["text_encoder"] = path
        return path
    if model is not None:
        return model.config.text_encoder
    if args.resume or args.init:
        folder = out / "last" if args.resume else checkpoint_dir(args.init)
        return NavigatorConfig.from_json_file(folder / "config.json").text_encoder
    return model_config(args.config).text_encoder


def build_model(args, out: Path, device: str, obj_feat_dim: int = 0, changes: dict | None = None):
    """The model a run starts from: ``--init``'s weights, or a fresh one of ``--config`` (with ``changes``,
    and an object projection of width ``obj_feat_dim`` for goal-oriented data)."""
    from ..models import Navigator

    if args.resume:
        return Navigator.from_pretrained(out / "last").to(device)
    if args.init:
        src = checkpoint_dir(args.init)
        model = Navigator.from_pretrained(src)
        return model.to(device)
    cfg = model_config(args.config).replace(**(changes or {}))
    if obj_feat_dim and not cfg.obj_feat_dim:
        cfg = cfg.replace(obj_feat_dim=obj_feat_dim)
    return Navigator(cfg).to(device)


def used_feature_files(data) -> dict:
    """run.json's record of the feature files a run read: ``view_features``/``object_features`` are the
    user-supplied files (a flag or the root's features/), None where the builder's output was read (found
    again from the data root); ``features_read`` lists the files actually read."""
    from ..data.feature_builder import default_out_dir

    built = default_out_dir(data.root).resolve()
    read = {"views": str(Path(data.features.path).resolve()),
            "objects": str(Path(data.objects.path).resolve()) if data.objects is not None else None}
    return {"view_features": None if Path(read["views"]).parent == built else read["views"],
            "object_features": None if read["objects"] is None or Path(read["objects"]).parent == built
            else read["objects"],
            "features_read": read}


def write_run_info(out: Path, args, stage: str, data_root: Path, data=None) -> None:
    mix = getattr(data, "features", None) if data is not None else None
    mix = {"view_feature_mix": [str(Path(p).resolve()) for p in mix.paths], "feature_mix_seed": mix.seed,
           "feature_mix_rule": "one file per training episode, drawn uniformly; validation the first"
           } if hasattr(mix, "for_episode") else {}
    info = {"stage": stage, "data_root": str(data_root.resolve()), "dataset": args.dataset,
            "config": getattr(args, "config", None), "init": getattr(args, "init", None),
            **(used_feature_files(data) if data is not None else {}), **mix,
            "command": " ".join(sys.argv), "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    atomic_write_text(out / "run.json", json.dumps(info, indent=1))


def train_from_args(args, stage: str = "train", step_factory=None, modules_fn=None, model=None) -> dict:
    """Run one training stage into ``args.out``; ``step_factory(trainer) -> step_fn`` selects the stage's
    losses, ``modules_fn(model) -> {name: module}`` adds trained modules (heads, projections). The directory is
    checked writable and locked first (``rundir.run_directory``); SIGTERM ends the run like SIGINT."""
    from .rundir import run_directory

    if args.resume and not Path(args.out).is_dir():
        raise ConfigError(f"--resume {args.out}: no such run directory")
    with run_directory(args.out):
        return _train_from_args(args, stage, step_factory, modules_fn, model)


def _train_from_args(args, stage, step_factory, modules_fn, model) -> dict:
    from ..data.root import resolve_data_root
    from .checkpoint import recover_checkpoints
    from .rundir import launch_rank
    from .data import load_data
    from .trainer import Trainer, seed_everything

    out = Path(args.out)
    for note in recover_checkpoints(out) if launch_rank() == 0 else ():   # what a killed save left behind
        print(f"qad: note: {note}", file=sys.stderr, flush=True)
    cfg = train_config_from_args(args, stage)
    info = {}
    if args.resume:
        if not (out / "last").exists():
            raise ConfigError(f"--resume {out}: no last/ checkpoint there")
        info = json.loads((out / "run.json").read_text())
        data_root = Path(info["data_root"])
    else:
        data_root = resolve_data_root(args.data_root)
        if (out / "last").exists():
            raise ConfigError(f"{out} already holds a run: pass --resume to continue it or choose another --out")
    seed_everything(cfg.seed)
    device = args.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is available")
    from ..data.feature_builder import resolve_features

    views, objects = run_feature_files(args, info)
    paths = resolve_features(data_root, views, objects, progress=not getattr(args, "no_progress", False))
    img_dim, obj_dim, changes = feature_widths(args, out, paths, get_task(cfg.dataset).grounding, model)
    text_encoder = run_text_encoder(args, out, model, changes)
    data = load_data(data_root, cfg.dataset, [*cfg.train_splits, *cfg.val_splits], blind=cfg.blind,
                     view_features=paths.views, object_features=paths.objects, img_feat_dim=img_dim,
                     obj_feat_dim=obj_dim, tokenizer_path=text_encoder)
    mix = feature_mix_files(args, info)
    if mix:
        mix_features(data, mix, cfg, img_dim)
    if args.resume:
        from ..models import Navigator

        model = Navigator.from_pretrained(out / "last").to(device)
    elif model is None:
        model = build_model(args, out, device, obj_feat_dim=data.objects.dim if data.objects is not None else 0,
                            changes=changes)
    trainer = Trainer(model, cfg, data, out, device=device, resume=args.resume,
                      progress=not getattr(args, "no_progress", False),
                      extra_modules=modules_fn(model) if modules_fn else None)
    if step_factory is not None:
        trainer.step_fn = step_factory(trainer)
    if trainer.rank == 0 and not args.resume:
        write_run_info(out, args, stage, data_root, data)
    t0 = time.time()
    summary = trainer.train()
    summary["seconds"] = round(time.time() - t0, 1)
    if trainer.rank == 0:
        best = summary["best"]
        msg = f"{stage}: {summary['iter']} iterations in {summary['seconds']:.0f} s; run in {out}"
        if best:
            m = best["metrics"]
            msg += f"; best at iter {best['iter']}: SR {m.get('sr', 0):.2f} SPL {m.get('spl', 0):.2f} (val_unseen)"
        print(msg, flush=True)
    return summary


def load_run_model(run: str | Path, prefer: str | None = None, device: str = "cpu"):
    from ..models import Navigator

    return Navigator.from_pretrained(checkpoint_dir(run, prefer)).to(device).eval()


def predict_from_args(args, model=None) -> int:
    """``model``: what drives the agent instead of the run's checkpoint (e.g. an ``OnnxNavigator``)."""
    from ..data.root import resolve_data_root
    from ..eval.evaluator import write_predictions
    from ..eval.rollouts import evaluate_split
    from .data import load_data

    from .rundir import check_out_file

    check_out_file(args.out)        # before any rollout: a bad --out fails first, in one line
    run = Path(args.run)
    info_file = run / "run.json"
    info = read_json(info_file) if info_file.exists() else {}
    info = info if isinstance(info, dict) else {}
    data_root = resolve_data_root(args.data_root) if args.data_root else Path(info.get("data_root") or resolve_data_root(None))
    cfg = TrainConfig.load(run / "train_config.json") if (run / "train_config.json").exists() else TrainConfig()
    if model is None:
        model = load_run_model(run, args.checkpoint, args.device)
    views, objects = run_feature_files(args, info)
    mcfg = model.config
    data = load_data(data_root, cfg.dataset, [args.split], blind=cfg.blind, view_features=views,
                     object_features=objects, img_feat_dim=mcfg.img_feat_dim,
                     obj_feat_dim=mcfg.obj_feat_dim or mcfg.img_feat_dim,
                     tokenizer_path=getattr(mcfg, "text_encoder", None))
    if getattr(args, "sample", None) is not None:
        episodes = data.splits[args.split]
        if not 0 < args.sample <= len(episodes):
            raise ConfigError(f"--sample {args.sample}: the {args.split} split has {len(episodes)} episodes")
        keep = np.sort(np.random.default_rng(args.seed).choice(len(episodes), args.sample, replace=False))
        data.splits[args.split] = [episodes[i] for i in keep]
    summary, _, preds = evaluate_split(model, data, args.split, max_steps=cfg.max_steps)
    write_predictions(args.out, preds, cfg.dataset)
    line = f"wrote {len(preds)} predictions to {args.out}"
    if summary:
        line += f" (SR {summary['sr']:.2f} SPL {summary['spl']:.2f})"
    print(line)
    return 0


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


def distill_from_args(args) -> dict:
    """Both distillation stages into ``args.out/pretrain`` and ``args.out/finetune``; ``best/`` at the top. The
    whole of ``args.out`` is locked for both (each stage locks its own folder too)."""
    from .rundir import run_directory

    with run_directory(args.out):
        return _distill_from_args(args)


def _check_same_tokenizer(args, teachers) -> None:
    """Teacher and student read the same token ids: their text encoders must share one tokenizer folder."""
    from ..data.text import resolve_encoder_dir

    if args.resume:
        return
    student = getattr(args, "text_encoder", None) or model_config(args.student_config).text_encoder
    mine = resolve_encoder_dir(student).resolve()
    for teacher in teachers:
        theirs = resolve_encoder_dir(teacher.config.text_encoder).resolve()
        if theirs != mine:
            raise ConfigError(f"the teacher's text encoder ({theirs}) and the student's ({mine}) differ: they must "
                              f"read the same token ids (give the student --text-encoder {theirs})")


def _distill_from_args(args) -> dict:
    import argparse
    import shutil

    from .checkpoint import publish, recover_checkpoints
    from .stages import distill_step_factory, freeze, pretrain_modules, pretrain_step_factory, projection_for

    out = Path(args.out)
    for note in recover_checkpoints(out):
        print(f"qad: note: {note}", file=sys.stderr, flush=True)
    teacher = freeze(load_run_model(args.teacher, "best", args.device))
    # the paper distils pretraining from the pretrained teacher and fine-tuning from the fine-tuned one
    pre_spec = getattr(args, "pretrain_teacher", None)
    pre_teacher = freeze(load_run_model(pre_spec, None, args.device)) if pre_spec else teacher
    _check_same_tokenizer(args, [teacher, pre_teacher])
    overrides = {}
    for flag, key in (("alpha", "distill_alpha"), ("weighting", "ntd_weighting"), ("branches", "ntd_branches"),
                      ("method", "distill_method")):
        if getattr(args, flag, None) is not None:
            overrides[key] = getattr(args, flag)
    if args.no_ntd:
        overrides["use_ntd"] = False
    if args.no_kl:
        overrides["use_kl"] = False
    base = {**train_options(args.train_config), **overrides}
    TrainConfig.from_dict(base, "distill options")
    out.mkdir(parents=True, exist_ok=True)
    cfg_file = out / "distill_config.json"   # the options given; each stage adds the task's defaults
    if not args.resume:
        atomic_write_text(cfg_file, json.dumps(base, indent=1))
        atomic_write_text(out / "teachers.json", json.dumps(
            {"pretrain": str(checkpoint_dir(pre_spec or args.teacher, None if pre_spec else "best").absolute()),
             "finetune": str(checkpoint_dir(args.teacher, "best").absolute())}, indent=1))

    def stage_args(name: str, iters: int, init):
        ns = argparse.Namespace(**vars(args))
        ns.out, ns.iters, ns.init, ns.config = str(out / name), iters, init, args.student_config
        ns.train_config = str(cfg_file)
        ns.resume = (out / name / "last").exists()
        return ns

    pre_iters = args.iters if args.pretrain_iters is None else args.pretrain_iters
    summaries = {}
    init = None
    if pre_iters > 0:
        pre = out / "pretrain"
        if not stage_done(pre):
            summaries["pretrain"] = train_from_args(
                stage_args("pretrain", pre_iters, None), stage="distill-pretrain",
                step_factory=pretrain_step_factory(pre_teacher),
                modules_fn=lambda m: pretrain_modules(m, pre_teacher))
        init = str(pre)
    fin = out / "finetune"
    if not stage_done(fin):
        summaries["finetune"] = train_from_args(
            stage_args("finetune", args.iters, init), stage="distill",
            step_factory=distill_step_factory(teacher), modules_fn=lambda m: projection_for(m, teacher))
    src = checkpoint_dir(fin)
    stale = out / ".best.tmp"                 # the copy of the pre-symlink scheme
    if stale.exists():
        shutil.rmtree(stale)
    publish(out / "best", lambda folder: shutil.copytree(src, folder, copy_function=link_or_copy, dirs_exist_ok=True))
    if (fin / "train_config.json").exists():
        shutil.copy(fin / "train_config.json", out / "train_config.json")
    shutil.copy(fin / "run.json", out / "run.json")
    return summaries
