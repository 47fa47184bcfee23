"""Save and load a navigator: ``<dir>/model.safetensors`` + ``<dir>/config.json`` (no pickle)."""

from __future__ import annotations

import os
from pathlib import Path

import torch

from ..errors import ConfigError, DataError
from ..paths import WEIGHTS_MANIFEST, atomic_write_bytes, atomic_write_text, file_sha256
from .config import NavigatorConfig

WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"
# A run checkpoint's JSON (qad.train.checkpoint): its "sha256" maps each file of the checkpoint to its digest
# (checked on load; a checkpoint written before the digests has none and loads as before).
DIGESTS_FILE = "trainer_state.json"


def _recorded_digests(directory: Path) -> tuple[Path, object] | None:
    """Where the sha256 of ``directory``'s files are recorded and what is recorded: a run checkpoint's
    ``DIGESTS_FILE``, else the ``WEIGHTS_MANIFEST`` of the shipped set it belongs to; None for neither."""
    from ..paths import read_json

    record = directory / DIGESTS_FILE
    if record.is_file():
        state = read_json(record)
        return (record, state["sha256"]) if isinstance(state, dict) and "sha256" in state else None
    manifest = directory.parent / WEIGHTS_MANIFEST
    data = read_json(manifest) if manifest.is_file() else None
    files = data.get("files") if isinstance(data, dict) else None
    prefix = f"{directory.name}/"
    if not isinstance(files, dict) or not any(isinstance(k, str) and k.startswith(prefix) for k in files):
        return None
    return manifest, {k[len(prefix) :]: v for k, v in files.items() if k.startswith(prefix)}


def check_digests(directory: str | os.PathLike, names=(WEIGHTS_NAME, CONFIG_NAME)) -> None:
    """The files ``names`` of a checkpoint are the bytes that were saved: each against the sha256 its
    ``DIGESTS_FILE`` records, or the shipped set's ``WEIGHTS_MANIFEST`` (``qad/demo_weights/teacher`` as a teacher or a
    run; DataError naming the file). Nothing recorded (an older checkpoint, a folder that is not a run checkpoint):
    nothing to check."""
    directory = Path(directory)
    found = _recorded_digests(directory)
    if found is None:
        return
    record, digests = found
    for name in names:
        want = digests.get(name) if isinstance(digests, dict) else None
        path = directory / name
        if not path.is_file():
            continue
        if not isinstance(want, str):  # a damaged record must not pass as an older checkpoint's
            raise DataError(record, f"sha256 records no digest of {name} (a damaged record): not loaded")
        try:
            got = file_sha256(path)
        except OSError as exc:
            raise DataError(path, f"cannot read: {exc.strerror or exc}") from None
        if got != want:
            raise DataError(
                path,
                f"changed since it was saved (sha256 {got[:12]}, {record.name} records {want[:12]}): a corrupt "
                "or edited checkpoint is not loaded",
            )


def save_pretrained(model, directory: str | os.PathLike, share_text: bool = False) -> None:
    """Write weights then config, each atomically. Tied tensors are cloned (safetensors forbids sharing).

    ``share_text``: leave out the text backbone's tensors (``text.bert.*``) and record their digest instead; only
    for a frozen, pretrained backbone (``text_frozen`` and ``text_init``) whose tensors are still exactly those
    of the encoder it was built from, which ``load_pretrained`` then rebuilds and checks (a checkpoint of a few MB
    instead of the encoder's 50-90)."""
    from safetensors.torch import save

    directory = Path(directory)
    tensors = {name: t.detach().to("cpu").clone().contiguous() for name, t in model.state_dict().items()}
    metadata = {"format": "pt"}
    if share_text:
        config = model.config
        if not (config.text_frozen and config.text_init):
            raise ConfigError("share_text: only a frozen pretrained text backbone (text_frozen, text_init) is shared")
        digest = text_digest(tensors)
        fresh = text_digest(_fresh_text_tensors(config))
        if digest != fresh:
            raise ConfigError(
                f"share_text: the model's text backbone (sha256 {digest[:12]}) is not the encoder's "
                f"{config.text_encoder or 'packaged MiniLM'} (sha256 {fresh[:12]}): it cannot be left out"
            )
        tensors = {k: v for k, v in tensors.items() if not k.startswith(TEXT_PREFIX)}
        metadata["text_backbone"] = digest
    atomic_write_bytes(directory / WEIGHTS_NAME, save(tensors, metadata=metadata))
    atomic_write_text(directory / CONFIG_NAME, model.config.to_json())


TEXT_PREFIX = "text.bert."


def text_digest(tensors: dict) -> str:
    """sha256 over the text backbone's tensors (``text.bert.*``: names, dtypes, shapes and bytes, in name order)."""
    import hashlib

    h = hashlib.sha256()
    for name in sorted(k for k in tensors if k.startswith(TEXT_PREFIX)):
        t = tensors[name].detach().to("cpu").contiguous()
        h.update(f"{name} {t.dtype} {list(t.shape)}\n".encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _fresh_text_tensors(config: NavigatorConfig) -> dict:
    """The text backbone's tensors as ``config``'s encoder gives them (keyed as in the navigator)."""
    from .encoders import build_text_backbone

    backbone = build_text_backbone(config.text_encoder, config.text_layers, pretrained=True)
    return {TEXT_PREFIX + k: v for k, v in backbone.state_dict().items()}


def run_checkpoint(directory: Path) -> Path:
    """A run folder's checkpoint: its best/, else its last/ (the first holding weights), else ``directory`` itself
    (a checkpoint folder)."""
    best = directory / "best"
    if (best.exists() or best.is_symlink()) and not (best / WEIGHTS_NAME).exists():
        raise DataError(
            best / WEIGHTS_NAME,
            "missing (a broken link or a damaged checkpoint): restore it, or remove best/ to use last/",
        )
    for name in ("best", "last"):
        if (directory / name / WEIGHTS_NAME).exists():
            return directory / name
    return directory


def load_pretrained(cls, directory: str | os.PathLike, map_location="cpu"):
    """Build ``cls`` (the navigator class) of ``config.json`` and load ``model.safetensors`` strictly.

    Raises ConfigError for a bad config and DataError naming every missing, unexpected or
    mis-shaped tensor, or a tensor holding NaN/inf.
    """
    from safetensors import SafetensorError, safe_open
    from safetensors.torch import load_file

    directory = run_checkpoint(Path(directory))
    check_digests(directory)  # a run checkpoint's files against the sha256 its JSON records
    config = NavigatorConfig.from_json_file(directory / CONFIG_NAME)
    weights = directory / WEIGHTS_NAME
    if not weights.exists():
        raise DataError(weights, "weights file not found")
    try:
        tensors = load_file(str(weights), device=str(map_location))
        with safe_open(str(weights), framework="pt") as f:
            shared = (f.metadata() or {}).get("text_backbone")
    except (SafetensorError, OSError) as exc:
        raise DataError(weights, f"cannot read safetensors: {exc}") from None
    upgrade = getattr(cls, "upgrade_state_dict", None)  # tensor names of an older layout of the class
    if upgrade is not None:
        tensors = upgrade(tensors)
    if shared is None:
        model = cls(config.replace(text_init=False))  # the file supplies every weight
        model.config = config
    else:  # the text backbone is the pretrained encoder's, left out of the file (save_pretrained's share_text)
        if not (config.text_frozen and config.text_init):
            raise DataError(weights, "leaves the text backbone out, but config.json's is not a frozen pretrained one")
        stored = sorted(k for k in tensors if k.startswith(TEXT_PREFIX))
        if stored:
            raise DataError(
                weights, f"leaves the text backbone out, yet holds {stored[0]} (and {len(stored) - 1} more)"
            )
        model = cls(config)
        own = text_digest(model.state_dict())
        if own != shared:
            raise DataError(
                weights,
                f"its text backbone is encoder {config.text_encoder or 'packaged MiniLM'}'s as it was (sha256 "
                f"{shared[:12]}), but that encoder here differs (sha256 {own[:12]}): install the encoder it was "
                "trained with, or retrain",
            )
        tensors = {**{k: v for k, v in model.state_dict().items() if k.startswith(TEXT_PREFIX)}, **tensors}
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
