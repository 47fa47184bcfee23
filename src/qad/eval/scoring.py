"""Score a prediction file (or records) against a split of a data root: ``evaluator.evaluate`` with the graphs and
episodes read for you."""

from __future__ import annotations

import os

from .metrics import DEFAULT_PROTOCOL


def evaluate_split_predictions(
    predictions, split: str = "val_unseen", data_root=None, dataset: str = "r2r", protocol: str = DEFAULT_PROTOCOL
) -> dict:
    """``predictions``: a file in the field's format, or a list of its records; ``data_root`` None: the built-in
    world. Returns ``evaluator.evaluate``'s result (``summary``, ``outcomes``, ``per_episode``, ``warnings``)."""
    from ..data.annotations import load_episodes
    from ..data.graph import GraphStore
    from ..data.root import resolve_data_root
    from .evaluator import evaluate, load_predictions, parse_predictions

    root = resolve_data_root(None if data_root is None else str(data_root))
    graphs = GraphStore(root)
    if isinstance(predictions, (str, os.PathLike)):
        predictions = load_predictions(predictions)
    elif isinstance(predictions, list):
        predictions = parse_predictions(predictions)
    return evaluate(graphs, load_episodes(root, dataset, split, graphs), predictions, protocol=protocol)
