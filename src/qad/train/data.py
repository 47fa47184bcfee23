"""What a run reads: graphs, features, tokenizer and the episodes of its splits (``load_data``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..data.annotations import Episode, load_episodes
from ..data.graph import GraphStore
from .tasks import get_task


@dataclass
class Data:
    """Everything a run reads: graphs, features, tokenizer, episodes per split."""

    root: Path
    graphs: GraphStore
    features: Any  # a FeatureStore, or an augmentation's mixture of them
    tokenizer: Any
    splits: dict[str, list[Episode]]
    objects: Any = None  # an ObjectFeatureStore, None for tasks without objects


def is_split_file(name) -> bool:
    """Whether a ``splits`` entry names an annotation file (a path) rather than a split of the dataset."""
    text = str(name)
    return isinstance(name, Path) or "/" in text or "\\" in text or text.endswith((".json", ".jsonl"))


def _episodes_of_file(path: Path, root: Path, dataset: str, graphs: GraphStore) -> list[Episode]:
    """Episodes of an annotation file of any name in ``dataset``'s release format (e.g. augmentation data)."""
    from ..data import annotations
    from ..errors import DataError

    if hasattr(annotations, "load_episode_file"):
        return annotations.load_episode_file(path, dataset, root, graphs)
    if dataset in ("rxr", "soon"):
        parse = annotations.parse_rxr if dataset == "rxr" else annotations.parse_soon
        episodes = parse(annotations.read_jsonl(path), path)
    else:
        from ..paths import read_json

        records = read_json(path)
        if not isinstance(records, list):
            raise DataError(path, "expected a list of records")
        if dataset == "reverie":
            from ..data.objects import BBoxIndex

            episodes = annotations.parse_reverie(records, path, BBoxIndex(root).object_viewpoints)
        else:
            episodes = annotations.parse_r2r(records, path, dataset)
    return annotations.validate_episodes(episodes, graphs, path)[0]


def load_data(
    root,
    dataset: str,
    splits,
    blind: bool = False,
    tokenizer_path=None,
    view_features: str | Path | None = None,
    object_features: str | Path | None = None,
    img_feat_dim: int | None = None,
    obj_feat_dim: int | None = None,
    progress: bool = True,
) -> Data:
    """Graphs, features, tokenizer and the episodes of ``splits`` (split names of the dataset, or paths of
    annotation files in its release format, keyed as given). Features: ``view_features``/``object_features``
    where given, else the root's (``qad.data.feature_builder.resolve_features``); ``img_feat_dim`` /
    ``obj_feat_dim`` (the model's widths; None: the file's) keep a wider file's first columns and refuse
    a narrower one. Goal-oriented datasets need object features."""
    from ..data.feature_builder import resolve_features
    from ..data.features import FeatureStore, ObjectFeatureStore
    from ..data.text import load_tokenizer
    from ..errors import DataError

    root = Path(root)
    graphs = GraphStore(root)
    paths = resolve_features(root, view_features, object_features, progress=progress)
    features = FeatureStore(paths.views, dim=img_feat_dim)
    tokenizer = load_tokenizer(tokenizer_path)
    loaded = {}
    for split in dict.fromkeys(splits):
        if is_split_file(split):
            eps = _episodes_of_file(Path(split), root, dataset, graphs)
        else:
            eps = load_episodes(root, dataset, split, graphs)
        if blind:
            for ep in eps:
                ep.instruction, ep.token_ids = "", None
        for scan in {e.scan for e in eps}:
            features.check_covers(scan, graphs[scan].viewpoints)
        loaded[str(split)] = eps
    objects = None
    if get_task(dataset).grounding:
        if paths.objects is None or not Path(paths.objects).exists():
            raise DataError(
                root,
                f"{dataset} needs object features: pass --object-features FILE, or put "
                "features/objects.h5 or object boxes (REVERIE/BBox/ or REVERIE/BBoxes.json) in the root",
            )
        objects = ObjectFeatureStore(paths.objects, dim=obj_feat_dim)
    return Data(root, graphs, features, tokenizer, loaded, objects)
