"""Training checkpoints: safetensors tensors plus JSON, written atomically, resumed exactly.

A checkpoint directory holds ``model.safetensors`` + ``config.json`` (the model's own
``save_pretrained``), ``optimizer.safetensors`` (every tensor of the optimizer state, the torch RNG
states and the trained side modules) and ``trainer_state.json`` (iteration, scheduler, sampler position,
Python/NumPy RNG states, best score). The directory is built beside its destination and renamed into place.
Checkpoints nothing resumes from (``best/``, the ``last/`` of a finished run) leave the optimizer's moments
out, and one whose weights equal another checkpoint's hard-links that one's model file instead of a copy.
"""

from __future__ import annotations

import json
import os
import random
import shutil
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ..errors import DataError
from ..paths import link_or_copy


def _flatten_optimizer(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors, meta = {}, {"param_groups": state["param_groups"], "state": {}}
    for pid, pstate in state["state"].items():
        entry = {}
        for key, value in pstate.items():
            if torch.is_tensor(value):
                tensors[f"state.{pid}.{key}"] = value.detach().cpu().contiguous()
                entry[key] = {"tensor": True}
            else:
                entry[key] = {"value": value}
        meta["state"][str(pid)] = entry
    return tensors, meta


def _unflatten_optimizer(tensors: dict, meta: dict) -> dict:
    state = {}
    for pid, entry in meta["state"].items():
        state[int(pid)] = {k: tensors[f"state.{pid}.{k}"] if v.get("tensor") else v["value"] for k, v in entry.items()}
    return {"state": state, "param_groups": meta["param_groups"]}


def rng_state() -> tuple[dict[str, torch.Tensor], dict]:
    tensors = {"rng.torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    py = random.getstate()
    np_state = np.random.get_state()
    meta = {"python": [py[0], list(py[1]), py[2]],
            "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])]}
    return tensors, meta


def set_rng_state(tensors: dict, meta: dict) -> None:
    torch.set_rng_state(tensors["rng.torch"])
    cuda = sorted(k for k in tensors if k.startswith("rng.cuda."))
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([tensors[k] for k in cuda])
    py = meta["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = meta["numpy"]
    np.random.set_state((n[0], np.asarray(n[1], dtype=np.uint32), n[2], n[3], n[4]))


def save_checkpoint(path: str | os.PathLike, model, optimizer, trainer_state: dict,
                    extra_tensors: dict[str, torch.Tensor] | None = None, same_weights_as: Path | None = None) -> Path:
    """Write a checkpoint directory atomically; ``trainer_state`` must be JSON-serialisable. ``optimizer``
    None leaves the moments out; ``same_weights_as`` names a checkpoint holding this model's weights."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    if same_weights_as is not None and (Path(same_weights_as) / "model.safetensors").exists():
        tmp.mkdir(parents=True)
        for name in ("model.safetensors", "config.json"):
            link_or_copy(Path(same_weights_as) / name, tmp / name)
    else:
        model.save_pretrained(tmp)
    tensors, meta = ({}, None) if optimizer is None else _flatten_optimizer(optimizer.state_dict())
    rng_t, rng_m = rng_state()
    tensors.update(rng_t)
    tensors.update(extra_tensors or {})
    save_file(tensors, str(tmp / "optimizer.safetensors"))
    state = dict(trainer_state, optimizer=meta, rng=rng_m)
    (tmp / "trainer_state.json").write_text(json.dumps(state, indent=1))
    old = path.with_name(f".{path.name}.old{os.getpid()}")
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    if old.exists():
        shutil.rmtree(old)
    return path


def load_checkpoint(path: str | os.PathLike, optimizer=None, restore_rng: bool = True) -> tuple[dict, dict]:
    """Restore optimizer and RNG states from a checkpoint; returns (trainer_state, extra tensors)."""
    path = Path(path)
    state_file, tensor_file = path / "trainer_state.json", path / "optimizer.safetensors"
    if not state_file.exists() or not tensor_file.exists():
        raise DataError(path, "not a training checkpoint (trainer_state.json / optimizer.safetensors missing)")
    state = json.loads(state_file.read_text())
    tensors = load_file(str(tensor_file))
    if optimizer is not None and state.get("optimizer") is not None:
        optimizer.load_state_dict(_unflatten_optimizer(tensors, state["optimizer"]))
    if restore_rng:
        set_rng_state(tensors, state["rng"])
    extra = {k: v for k, v in tensors.items() if not k.startswith(("state.", "rng."))}
    return state, extra
