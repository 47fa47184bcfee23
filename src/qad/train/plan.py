"""A run resolved once: ``RunPlan`` is everything one training stage reads (its recipe, its model and where that
comes from, the data root, the feature files, the text encoder), decided in one place: ``plan_run`` builds a new
run's plan from typed arguments (and checks them before any data is read), ``RunPlan.from_run`` a stopped run's
from its folder's records (``run.json``, ``train_config.json``) to resume it. ``DistillPlan`` (``plan_distill``) is
a distillation's: its two stages' plans come from it. ``qad.train.runs`` runs them; ``qad.commands`` only turns
flags into these arguments."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError, DataError
from ..paths import read_json
from ..schema import Rule, check_value, each
from .config import TrainConfig

if TYPE_CHECKING:
    from ..models import NavigatorConfig

DEFAULT_MODEL = "teacher-small"  # the model config of a new run that names none


def model_config(spec):
    """A preset name, a model config JSON file, or a NavigatorConfig itself."""
    from ..models import NavigatorConfig, get_config

    if isinstance(spec, NavigatorConfig):
        return spec
    spec = str(spec)
    if _is_file(spec):
        return NavigatorConfig.from_json_file(spec)
    return get_config(spec)


def _is_file(spec: str) -> bool:
    """Whether a ``--config`` names a file rather than a preset: a .json name, a path (``/dev/null``, a folder:
    before, "unknown preset '/dev/null'") or anything that exists."""
    return spec.endswith(".json") or "/" in spec or os.sep in spec or os.path.lexists(spec)


def checkpoint_dir(run: str | Path, prefer: str | None = None) -> Path:
    """The checkpoint folder of a run: ``prefer`` (``best`` or ``last``) exactly when named — a missing one is
    an error naming those that exist, never the other silently — else ``best/``, else ``last/``, else the
    folder itself when it is a checkpoint."""
    from ..models.io import run_checkpoint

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
                else _not_a_folder(run) or "it has no checkpoint"
            )
        )
        raise ConfigError(f"{run}: no {prefer}/ checkpoint ({prefer}/model.safetensors); {has}")
    found = run_checkpoint(run)
    if found != run or (run / "model.safetensors").exists():
        return found
    why = _not_a_folder(run)
    raise ConfigError(f"{run}: no checkpoint (best/ or last/ with model.safetensors){'; ' + why if why else ''}")


def _not_a_folder(path: Path) -> str | None:
    """Why ``path``, named as a run or a checkpoint folder, is none at all (missing, a file), or None."""
    if path.is_dir():
        return None
    if path.exists():
        return "it is a file, not a run or a checkpoint folder (name the folder that holds it)"
    return "no such folder" if not path.is_symlink() else "a link to nothing"


@dataclass(frozen=True)
class ModelSource:
    """Where a run's model comes from (``kind``): a fresh model of ``spec`` (a ``preset`` name, a model config
    ``file``, or a NavigatorConfig: ``config``); the weights and config of the run ``init`` (``init``); or the run's
    own ``last/`` (``resume``). ``checkpoint``: the folder a trained model is read from (init's best/, else last/;
    ``out/last``). ``spec`` beside a trained model is the config run.json names (with ``init``, the same as its)."""

    spec: str | NavigatorConfig | None = None
    init: str | None = None
    checkpoint: Path | None = None
    resume: bool = False

    @classmethod
    def fresh(cls, spec) -> ModelSource:
        """A fresh model of ``spec``, checked here (a bad preset name or config file fails before any data)."""
        model_config(spec)
        return cls(spec=spec if not isinstance(spec, Path) else str(spec))

    @property
    def kind(self) -> str:
        if self.resume:
            return "resume"
        if self.init is not None:
            return "init"
        if not isinstance(self.spec, str):
            return "config"
        return "file" if _is_file(self.spec) else "preset"

    @property
    def trained(self) -> bool:
        """Whether the model is read from a checkpoint (it keeps its own widths and text encoder)."""
        return self.checkpoint is not None

    @property
    def name(self) -> str | None:
        """How run.json names the model config: the preset or file as given (None for a NavigatorConfig)."""
        return self.spec if isinstance(self.spec, str) else None

    def config(self) -> NavigatorConfig:
        """The model's config as declared: its checkpoint's, or the fresh one of ``spec`` (before the data's
        feature widths)."""
        from ..models import NavigatorConfig

        if self.checkpoint is not None:
            return NavigatorConfig.from_json_file(self.checkpoint / "config.json")
        return model_config(self.spec)

    def states(self, name: str) -> bool:
        """Whether a fresh model's config file (not a preset, not a NavigatorConfig) sets ``name`` itself."""
        if self.kind != "file":
            return False
        try:
            return name in json.loads(Path(str(self.spec)).read_text())
        except (OSError, ValueError):
            return False


_A_PATH = Rule(lambda v: v != "" and v.isprintable(), "a path without control characters")
# what qad itself resolved before recording it: "" (read as "not recorded": the built-in world, the root's own
# features) or a relative path (read from wherever the command runs) never passes for the run's own file
_RESOLVED = Rule(lambda v: _A_PATH(v) and os.path.isabs(v), "an absolute path without control characters")
# The fields of a run.json a run is read back from (resumed, predicted with), each typed: a damaged or hand-edited
# record is one line naming its file and field, never a traceback nor a run that reads other files than it recorded.
RECORD_FIELDS = {
    **{name: (str | None, _A_PATH) for name in ("config", "init")},
    **{name: (str | None, _RESOLVED) for name in ("data_root", "view_features", "object_features")},
    "view_feature_mix": (list[str] | None, each(_RESOLVED)),
    "stage": (str | None, None),
    **{name: (dict | None, None) for name in ("feature_digests", "annotation_digests", "connectivity_digests")},
}


def read_run_record(path: str | os.PathLike) -> dict:
    """A run's ``run.json``: a JSON object whose ``RECORD_FIELDS`` are of their types (DataError / ConfigError
    naming the file and the field otherwise)."""
    info = read_json(path)
    if not isinstance(info, dict):
        raise DataError(path, f"not a run record (a JSON object), got {type(info).__name__}")
    for name, (tp, rule) in RECORD_FIELDS.items():
        check_value(name, info.get(name), tp, rule, source=str(path))
    return info


@dataclass(frozen=True)
class FeatureFiles:
    """The feature files a run reads: ``views`` / ``objects`` given or recorded (None: the data root's own, or
    those built from its boxes); ``mix``: an augmentation's view files, two or more (each training episode reads
    one, validation the first, which is ``views``)."""

    views: Path | None = None
    objects: Path | None = None
    mix: tuple[Path, ...] = ()

    @classmethod
    def of(cls, view_features=None, object_features=None) -> FeatureFiles:
        """The files given: ``view_features`` a file or an augmentation's list of them."""
        several = isinstance(view_features, (list, tuple))
        views = view_features[0] if several and view_features else view_features
        mix = tuple(Path(f) for f in view_features) if several and len(view_features) > 1 else ()
        return cls(Path(views) if views else None, Path(object_features) if object_features else None, mix)

    @classmethod
    def recorded(cls, info: dict) -> FeatureFiles:
        """The files a run.json records (``view_features``, ``object_features``, ``view_feature_mix``)."""
        files = cls.of(info.get("view_features"), info.get("object_features"))
        mix = info.get("view_feature_mix") or []
        return dataclasses.replace(files, mix=tuple(Path(f) for f in mix)) if len(mix) > 1 else files

    def over(self, recorded: FeatureFiles) -> FeatureFiles:
        """These files where given, ``recorded``'s for the rest (view files given replace a recorded mix)."""
        views = self.views or recorded.views
        return FeatureFiles(views, self.objects or recorded.objects, self.mix if self.views else recorded.mix)


def _resumed_by(out: Path, stage: str, asked: str) -> str:
    """Why the run in ``out`` of the recorded ``stage`` is not resumed as ``asked``, and what continues it."""
    if stage in ("distill", "distill-pretrain"):
        return (
            f"a stage of the distillation {out.parent} (run.json: stage {stage!r}), not a {asked} run: its teacher "
            f"trains it; continue it with qad distill --resume --out {out.parent}"
        )
    return f"a qad {stage} run (run.json: stage {stage!r}), not a {asked} one; continue it with qad {stage} --resume"


@dataclass(frozen=True)
class RunPlan:
    """One training stage resolved: its folder ``out``, its ``recipe`` (a resumed run's saved one), its ``model``
    source, its (resolved) ``data_root`` and ``features``, a fresh model's ``text_encoder`` folder (absolute; None:
    the model config's own), its ``stage`` name (``train``, ``pretrain``, ``distill-pretrain``, ``distill``) and the
    ``warnings`` run.json records."""

    out: Path
    recipe: TrainConfig
    model: ModelSource
    data_root: Path
    features: FeatureFiles = FeatureFiles()
    text_encoder: str | None = None
    stage: str = "train"
    warnings: tuple[str, ...] = ()

    @property
    def resume(self) -> bool:
        return self.model.resume

    @classmethod
    def from_run(cls, out, features: FeatureFiles = FeatureFiles(), stage: str | None = None) -> RunPlan:
        """The plan of the run in ``out``, to resume it: its saved recipe, data root, model config and feature
        files (``features`` given replace those recorded: a moved file); ``stage`` defaults to the recorded one."""
        out = Path(out)
        if not (out / "train_config.json").is_file():
            raise ConfigError(f"--resume {out}: no train_config.json there (not a run to continue)")
        recipe = TrainConfig.load(out / "train_config.json")
        info = read_run_record(out / "run.json") if (out / "run.json").is_file() else None
        if not isinstance(info, dict) or not info.get("data_root"):
            raise ConfigError(f"--resume {out}: its run.json (the data root it trained on) is missing or unreadable")
        if not Path(info["data_root"]).is_dir():  # before, "no view features and no object boxes" in a root not there
            raise ConfigError(
                f"--resume {out}: the data root it trained on, {info['data_root']}, is not a folder (moved or "
                "removed?); put it back there to resume, or start a new run in another --out"
            )
        recorded = info.get("stage")
        if stage is not None and recorded is not None and recorded != stage:
            # before, `qad train --resume` of a distillation's stage went on without its teacher, and `qad pretrain
            # --resume` of a train run with the pretraining losses (refused only by luck, by the optimizer's groups)
            raise ConfigError(f"--resume {out}: {_resumed_by(out, recorded, stage)}")
        model = ModelSource(spec=info.get("config"), init=info.get("init"), checkpoint=out / "last", resume=True)
        return cls(
            out,
            recipe,
            model,
            Path(info["data_root"]),
            features.over(FeatureFiles.recorded(info)),
            stage=stage or info.get("stage") or "train",
        )

    def differences(self, asked: dict[str, Any]) -> list[str]:
        """The keys of ``asked`` whose value is not this plan's (what resuming with them would change):
        ``TrainConfig`` fields against the recipe, ``model`` against the config run.json names, ``data_root``
        against the run's; any other key is a change."""
        recipe = _as_recorded(self.recipe.to_dict())

        def same(key: str, value) -> bool:
            if key == "model":
                return value == self.model.name
            if key == "data_root":
                return Path(value).resolve() == self.data_root.resolve()
            return key in recipe and _as_recorded(value) == recipe[key]

        return [key for key, value in asked.items() if not same(key, value)]


def _as_recorded(value):
    """A value as a JSON record holds it (tuples as lists)."""
    return json.loads(json.dumps(value))


def plan_run(
    out,
    recipe: TrainConfig,
    model=None,
    *,
    init=None,
    data_root=None,
    view_features=None,
    object_features=None,
    text_encoder=None,
    train_on_val: bool = False,
    stage: str = "train",
) -> RunPlan:
    """A new run's plan from its typed arguments, each checked here, before any data is read.

    ``recipe``: the stage's TrainConfig (``config.make_train_config``). ``model``: a preset name, a model config file
    or a NavigatorConfig (default ``DEFAULT_MODEL``); ``init``: a run whose weights and model config the run starts
    from instead (a ``model`` beside it must be that config). ``data_root``: a dataset root (None: the built-in
    world). ``view_features``: a file, or several (an augmentation); ``object_features``: a file (default: the
    root's own). ``text_encoder``: a local BERT-family folder for a fresh model. ``train_on_val``: allow a
    validation split among the training splits (recorded in run.json as a warning)."""
    from ..data.root import resolve_data_root

    source = _model_source(model, init)
    encoder = _text_encoder(text_encoder, source)
    root = resolve_data_root(None if data_root is None else str(data_root))
    warnings = check_splits(recipe, root, train_on_val)
    features = FeatureFiles.of(view_features, object_features)
    return RunPlan(Path(out), recipe, source, root, features, encoder, stage, warnings)


def _model_source(model, init) -> ModelSource:
    if init is None:
        return ModelSource.fresh(DEFAULT_MODEL if model is None else model)
    checkpoint = checkpoint_dir(init)
    if model is not None:
        differ = init_config_differences(init, model_config(model))
        if differ:
            raise ConfigError(
                f"--init {init} brings that run's model config, and --config {model} "
                f"differs from it ({', '.join(differ)}): drop --config"
            )
    # recorded absolute: run.json's init is read back (``qad viz learning``'s lineage) from wherever that command runs
    init = str(Path(init).absolute())
    return ModelSource(spec=str(model) if isinstance(model, Path) else model, init=init, checkpoint=checkpoint)


def init_config_differences(init, named) -> list[str]:
    """The fields in which the model config ``named`` differs from the one the run ``init`` brings (the feature
    widths, which a new model takes from the data, and ``text_init`` aside)."""
    from ..models import NavigatorConfig

    brought = NavigatorConfig.from_json_file(checkpoint_dir(init) / "config.json")
    return [
        f.name
        for f in dataclasses.fields(brought)
        if f.name not in ("img_feat_dim", "obj_feat_dim", "text_init")
        and getattr(brought, f.name) != getattr(named, f.name)
    ]


def _text_encoder(text_encoder, source: ModelSource) -> str | None:
    """A fresh model's text encoder folder, checked (transformers reads it) and absolute; None when not given."""
    from ..data.text import check_encoder_dir

    if not text_encoder:
        return None
    if source.trained:
        raise ConfigError(
            "--text-encoder builds a fresh model's text encoder: a run continued or started "
            "from another (--resume, --init) keeps its own"
        )
    return str(check_encoder_dir(text_encoder).resolve())


def check_splits(recipe: TrainConfig, data_root: Path, train_on_val: bool = False) -> tuple[str, ...]:
    """Refuse what a run would silently get wrong: a validation split without goals (it would be left out of every
    validation: DataError naming the split and its file), a training split named twice (a split and its file's path
    count as one), a validation split among the training splits unless ``train_on_val``. Returns the warnings
    run.json records (the validation splits trained on)."""
    from ..data.annotations import annotation_file, load_episodes, require_goals, split_problems
    from ..data.graph import GraphStore

    if recipe.val_every:
        graphs = GraphStore(data_root)
        for name in recipe.val_splits:
            episodes = load_episodes(data_root, recipe.dataset, name, graphs)
            require_goals(episodes, annotation_file(data_root, recipe.dataset, name), name, "validate the run")
    twice, on_val = split_problems(data_root, recipe.dataset, recipe.train_splits, recipe.val_splits)
    if twice:
        raise ConfigError(
            f"--train-splits names {', '.join(twice)} twice: each episode would be trained on twice as often; "
            "name each split once"
        )
    if on_val and not train_on_val:
        raise ConfigError(
            f"--train-splits holds {', '.join(on_val)}, which chooses best/ and is reported as held out: drop "
            "it, or pass --train-on-val (run.json then records the warning)"
        )
    return tuple(f"trains on {entry}: its scores are not held out" for entry in on_val)


@dataclass(frozen=True)
class DistillPlan:
    """A distillation resolved: the ``student``'s fresh model source, the ``teacher`` run (its best/ teaches
    fine-tuning) and ``pretrain_teacher`` (pretraining's; None: the teacher), the recipes of the stages
    (``pretrain`` None: skipped), the ``options`` as given (recorded in distill_config.json), and the data root,
    feature files and text encoder the stages read; ``resume``: go on with a stopped distillation."""

    out: Path
    teacher: Path
    student: ModelSource
    finetune: TrainConfig
    pretrain: TrainConfig | None
    data_root: Path
    features: FeatureFiles = FeatureFiles()
    text_encoder: str | None = None
    pretrain_teacher: Path | None = None
    options: dict = field(default_factory=dict)
    resume: bool = False
    warnings: tuple[str, ...] = ()

    def stage(self, name: str) -> RunPlan:
        """The plan of the stage ``name`` (``pretrain`` or ``finetune``): resumed where its ``last/`` exists, else a
        new run (fine-tuning starts from the pretraining stage's weights when there is one)."""
        out = self.out / name
        stage = "distill-pretrain" if name == "pretrain" else "distill"
        if (out / "last").exists():
            return RunPlan.from_run(out, self.features, stage)
        recipe = self.pretrain if name == "pretrain" else self.finetune
        assert recipe is not None, "a skipped stage has no plan"
        if name == "finetune" and self.pretrain is not None:
            pre = self.out / "pretrain"
            model = ModelSource(spec=self.student.spec, init=str(pre.absolute()), checkpoint=checkpoint_dir(pre))
            return RunPlan(out, recipe, model, self.data_root, self.features, None, stage, self.warnings)
        encoder = self.text_encoder
        return RunPlan(out, recipe, self.student, self.data_root, self.features, encoder, stage, self.warnings)


def plan_distill(
    out,
    teacher,
    student,
    finetune: TrainConfig,
    pretrain: TrainConfig | None = None,
    *,
    options: dict | None = None,
    pretrain_teacher=None,
    data_root=None,
    resume: bool = False,
    view_features=None,
    object_features=None,
    text_encoder=None,
    train_on_val: bool = False,
) -> DistillPlan:
    """A distillation's plan from its typed arguments, checked as ``plan_run`` checks a run's: the student's
    fresh model config ``student``, the ``teacher`` run, the recipes of fine-tuning (``finetune``) and of the
    pretraining stage (``pretrain``; None skips it), the ``options`` as given (a recipe and the distillation
    options, recorded in distill_config.json). On ``resume`` the data root a started stage recorded stands where
    none is given."""
    from ..data.root import resolve_data_root

    out = Path(out)
    options = dict(options or {})
    TrainConfig.from_dict(options, "distill options")
    if resume:
        student, finetune, pretrain = _stages_as_recorded(out, student, finetune, pretrain)
    source = ModelSource.fresh(student)
    encoder = _text_encoder(text_encoder, source)
    if data_root is None and resume:
        data_root = _recorded_root(out)
    if resume:
        teacher, pretrain_teacher = _resumed_teachers(out, teacher, pretrain_teacher)
    elif teacher is None:
        raise ConfigError("qad distill needs --teacher RUN_DIR (a trained teacher run or checkpoint folder)")
    root = resolve_data_root(None if data_root is None else str(data_root))
    if pretrain is not None:
        check_splits(pretrain, root, train_on_val)
    warnings = check_splits(finetune, root, train_on_val)
    features = FeatureFiles.of(view_features, object_features)
    return DistillPlan(
        out,
        Path(teacher),
        source,
        finetune,
        pretrain,
        root,
        features,
        encoder,
        None if pretrain_teacher is None else Path(pretrain_teacher),
        options,
        resume,
        warnings,
    )


DISTILL_STAGES = "distill_stages.json"  # a distillation's planned stages, written before its first stage starts


def distill_stages_record(student: str | None, finetune: TrainConfig, pretrain: TrainConfig | None) -> dict:
    """What ``DISTILL_STAGES`` holds: the student's config as run.json names it, and both stages' recipes."""
    return {
        "student": student,
        "pretrain": None if pretrain is None else pretrain.to_dict(),
        "finetune": finetune.to_dict(),
    }


def _read_stages(path: Path) -> tuple[str | None, TrainConfig, TrainConfig | None]:
    data = read_json(path)
    shape_ok = (
        isinstance(data, dict)
        and isinstance(data.get("finetune"), dict)
        and (data.get("pretrain") is None or isinstance(data.get("pretrain"), dict))
        and (data.get("student") is None or (isinstance(data.get("student"), str) and data["student"] != ""))
    )
    if not shape_ok:
        raise DataError(
            path,
            "not a distillation's stages: an object with student (a config name or null), pretrain (a "
            "training config or null) and finetune (a training config)",
        )
    pretrain = None if data["pretrain"] is None else TrainConfig.from_dict(data["pretrain"], f"{path} (pretrain)")
    return data.get("student"), TrainConfig.from_dict(data["finetune"], f"{path} (finetune)"), pretrain


def _stages_as_recorded(out: Path, student, finetune: TrainConfig, pretrain: TrainConfig | None):
    """A resumed distillation's student config and stage recipes as its started stages recorded them (a stage's
    run.json ``config``, its train_config.json; pretraining skipped where fine-tuning started without its
    checkpoint): before, ``--resume`` (which takes no such flag) planned them from the flags' defaults, so that a
    distillation made with ``--pretrain-iters 0`` and its own ``--student-config`` started a pretraining stage of
    ``student-small`` there. A stage not started yet takes its recipe from ``DISTILL_STAGES`` (what the first
    command planned), or, in a distillation recorded before that file, ``finetune`` / ``pretrain`` as given (with a
    note on stderr when fine-tuning is planned so)."""
    started = [name for name in ("pretrain", "finetune") if (out / name / "train_config.json").is_file()]
    planned = out / DISTILL_STAGES
    if planned.is_file():
        name, finetune, pretrain = _read_stages(planned)
        student = name or student
    elif started == ["pretrain"]:
        print(
            f"qad: note: {out}: its fine-tuning stage has not started and was not recorded (a distillation made before "
            f"{DISTILL_STAGES}): it is planned from this command's flags",
            file=sys.stderr,
            flush=True,
        )
    if not started:
        return student, finetune, pretrain
    info_file = out / started[0] / "run.json"
    info = read_run_record(info_file) if info_file.is_file() else {}
    student = info.get("config") or student
    if "finetune" in started:
        finetune = TrainConfig.load(out / "finetune" / "train_config.json")
        if not (out / "pretrain" / "last").exists():  # fine-tuning starts once pretraining is done, or skipped
            pretrain = None
    if pretrain is not None and "pretrain" in started:
        pretrain = TrainConfig.load(out / "pretrain" / "train_config.json")
    return student, finetune, pretrain


def recorded_teachers(out: Path) -> tuple[Path, Path | None]:
    """The teachers a distillation in ``out`` recorded in its ``teachers.json``: the fine-tuning teacher's
    checkpoint and the pretraining teacher's (None: the same one)."""
    from .rundir import output_kind

    record = out / "teachers.json"
    if not out.is_dir():
        what = "is not a folder" if os.path.lexists(out) else "no such folder"
        raise ConfigError(f"--resume {out}: {what} (name the distillation's run folder to continue)")
    kind = output_kind(out)
    if kind not in (None, "distill"):
        raise ConfigError(f"--resume {out}: holds a qad {kind} output, not a distillation to continue")
    if not record.is_file():
        raise ConfigError(
            f"--resume {out}: no teachers.json there (not a distillation that started, or one recorded before "
            "it); name its --teacher"
        )
    saved = read_json(record)
    paths = {}
    for stage in ("finetune", "pretrain"):
        value = saved.get(stage) if isinstance(saved, dict) else None
        if not isinstance(value, str) or not value or "\x00" in value:
            raise DataError(record, f"{stage} names no teacher checkpoint (a damaged record)", record=stage)
        paths[stage] = Path(value)
    pre = None if paths["pretrain"] == paths["finetune"] else paths["pretrain"]
    return paths["finetune"], pre


def teacher_checkpoint(teacher: str | Path) -> Path:
    """The checkpoint a distillation's teacher is: a run's ``best/`` (never its ``last/``), or ``teacher`` itself
    when it is a checkpoint folder with no best/ (the shipped ``qad/demo_weights/teacher``, a downloaded one)."""
    teacher = Path(teacher)
    if (teacher / "model.safetensors").is_file() and not (teacher / "best" / "model.safetensors").is_file():
        return teacher
    return checkpoint_dir(teacher, "best")


def _resumed_teachers(out: Path, teacher, pretrain_teacher) -> tuple[Path, Path | None]:
    """A resumed distillation's teachers: those its ``teachers.json`` records where no --teacher (or
    --pretrain-teacher) is given; one given that is not the recorded one is refused, naming both."""
    if not (out / "teachers.json").is_file() and teacher is not None:
        return Path(teacher), None if pretrain_teacher is None else Path(pretrain_teacher)
    fin, pre = recorded_teachers(out)
    given = (
        ("--teacher", teacher, fin, teacher_checkpoint),
        ("--pretrain-teacher", pretrain_teacher, pre or fin, checkpoint_dir),
    )
    for flag, value, recorded, resolve in given:
        if value is None:
            continue
        try:
            same = resolve(value).absolute() == recorded.absolute()
        except (ConfigError, DataError):
            same = False
        if not same:
            raise ConfigError(
                f"{flag} {value}: is not the teacher this distillation recorded ({out / 'teachers.json'} names "
                f"{recorded}); drop {flag} to resume with the recorded one"
            )
    return fin, pre


def _recorded_root(out: Path) -> str | None:
    """The data root a started stage of the distillation in ``out`` recorded (None: no stage started)."""
    for name in ("finetune", "pretrain"):
        info = read_json(out / name / "run.json") if (out / name / "run.json").is_file() else None
        if isinstance(info, dict) and info.get("data_root"):
            return str(info["data_root"])
    return None
