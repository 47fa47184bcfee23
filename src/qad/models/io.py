"""Save and load a navigator: ``<dir>/model.safetensors`` + ``<dir>/config.json`` (no pickle)."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import DataError
from ..paths import atomic_write_bytes, atomic_write_text
from .config import NavigatorConfig

WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"


def save_pretrained(model, directory: str | os.PathLike) -> None:
    """Write weights then config, each atomically. Tied tensors are cloned (safetensors forbids sharing)."""
    from safetensors.torch import save

    directory = Path(directory)
    tensors = {name: t.detach().to("cpu").clone().contiguous() for name, t in model.state_dict().items()}
    atomic_write_bytes(directory / WEIGHTS_NAME, save(tensors, metadata={"format": "pt"}))
    atomic_write_text(directory / CONFIG_NAME, model.config.to_json())


def load_pretrained(cls, directory: str | os.PathLike, map_location="cpu"):
    """Build ``cls`` (the navigator class) of ``config.json`` and load ``model.safetensors`` strictly.

    Raises ConfigError for a bad config and DataError naming every missing, unexpected or
    mis-shaped tensor, or a tensor holding NaN/inf.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    directory = Path(directory)
    config = NavigatorConfig.from_json_file(directory / CONFIG_NAME)
    weights = directory / WEIGHTS_NAME
    if not weights.exists():
        raise DataError(weights, "weights file not found")
    try:
        tensors = load_file(str(weights), device=str(map_location))
    except (SafetensorError, OSError) as exc:
        raise DataError(weights, f"cannot read safetensors: {exc}") from None
    model = cls(config.replace(text_init=False))  # the file supplies every weight
    model.config = config
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    misshaped = sorted(
        f"{k} {list(tensors[k].shape)} != {list(v.shape)}"
        for k, v in expected.items()
        if k in tensors and tensors[k].shape != v.shape
    )
    problems = (
        [f"missing tensors: {', '.join(missing)}"] * bool(missing)
        + [f"unexpected tensors: {', '.join(unexpected)}"] * bool(unexpected)
        + [f"mis-shaped tensors: {', '.join(misshaped)}"] * bool(misshaped)
    )
    if problems:
        raise DataError(weights, "does not match config.json: " + "; ".join(problems))
    nonfinite = [k for k, t in tensors.items() if t.is_floating_point() and not bool(t.isfinite().all())]
    if nonfinite:
        more = f" (and {len(nonfinite) - 1} more)" if len(nonfinite) > 1 else ""
        raise DataError(weights, f"non-finite values (NaN/inf) in tensor {nonfinite[0]}{more}")
    model.load_state_dict(tensors, strict=True)
    return model.to(map_location)
