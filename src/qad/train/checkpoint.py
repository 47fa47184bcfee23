"""Training checkpoints: safetensors tensors plus JSON, written atomically, resumed exactly.

A checkpoint directory holds ``model.safetensors`` + ``config.json`` (the model's own
``save_pretrained``), ``optimizer.safetensors`` (every tensor of the optimizer state, the torch RNG
states and the trained side modules) and ``trainer_state.json`` (iteration, scheduler, sampler position,
Python/NumPy RNG states, best score). Checkpoints nothing resumes from (``best/``, the ``last/`` of a finished
run) leave the optimizer's moments out, and one whose weights equal another checkpoint's hard-links that one's
model file instead of a copy.

Crash safety: ``run/last`` and ``run/best`` are relative symlinks to versioned directories
``run/.ckpt/<name>.<n>``. A save builds ``.ckpt/.<name>.<n>.tmp<pid>`` (every file fsynced), renames it to
``.ckpt/<name>.<n>`` and then swaps the symlink with one ``os.replace``, so that at every instant ``run/<name>``
is either the old or the new complete checkpoint; the old version is removed afterwards. ``recover_checkpoints``
(at every start and resume) removes what a killed save left behind (temp folders, temp links, versions no link
names), points a missing link at its newest complete version, and converts a pre-symlink run's real
``last/``/``best/`` folders. Weights (and every other floating tensor) are checked finite before anything is
written (``RunFault``) and when loaded (``DataError`` naming the file and the tensor). ``trainer_state.json`` records
the sha256 of every other file (``"sha256"``), checked whenever they are loaded (``models.io.check_digests``): a
flipped byte that still reads as a finite weight is refused, not used; checkpoints older than the digests load as
before.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from safetensors.torch import load as load_bytes
from safetensors.torch import save as save_bytes

from ..errors import DataError, RunFault
from ..models.io import DIGESTS_FILE, check_digests
from ..paths import file_sha256, link_or_copy, read_json

STORE = ".ckpt"
# the files whose sha256 a checkpoint's trainer_state.json records ("sha256"), checked whenever they are loaded
CHECKED = ("model.safetensors", "config.json", "optimizer.safetensors")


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
    # numpy types get_state() as dict | tuple; legacy=True (the default) gives the tuple
    np_state: tuple = np.random.get_state()  # type: ignore[assignment]
    meta = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy": [np_state[0], np_state[1].tolist(), int(np_state[2]), int(np_state[3]), float(np_state[4])],
    }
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


def nonfinite_tensors(tensors: dict, prefix: str = "") -> list[str]:
    """Names of the floating-point tensors of ``tensors`` holding a NaN or an infinity."""
    return [
        prefix + k
        for k, v in tensors.items()
        if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())
    ]


def _write(path: Path, data: bytes) -> None:
    with open(path, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _discard(path: Path) -> None:
    """Remove a folder, file or link, quietly (the cleanup of a failed save; recovery redoes it)."""
    try:
        if path.is_symlink() or path.is_file():
            path.unlink()
        elif path.is_dir():
            shutil.rmtree(path, ignore_errors=True)
    except OSError:
        pass


_VERSION = re.compile(r"^(?P<name>[A-Za-z0-9_-]+)\.(?P<n>\d+)$")
_NUMBER = re.compile(r"^\.?[A-Za-z0-9_-]+\.(\d+)")


def _next_number(store: Path) -> int:
    numbers = [int(m.group(1)) for p in store.iterdir() if (m := _NUMBER.match(p.name))]
    return max(numbers, default=0) + 1


def _target(link: Path) -> Path | None:
    """The folder a checkpoint link names (``None`` for a missing link or a real folder)."""
    if not link.is_symlink():
        return None
    return link.parent / os.readlink(link)


def _point(path: Path, version: Path) -> None:
    """Make ``path`` a symlink to ``version`` in one ``os.replace``."""
    link = path.with_name(f".{path.name}.link{os.getpid()}")
    _discard(link)
    os.symlink(os.path.relpath(version, path.parent), link)
    os.replace(link, path)
    _fsync_dir(path.parent)


def _adopt(path: Path) -> None:
    """A real ``last/``/``best/`` folder (a run from before the symlinks) becomes a version with a link."""
    store = path.parent / STORE
    store.mkdir(exist_ok=True)
    version = store / f"{path.name}.{_next_number(store)}"
    os.rename(path, version)  # a kill here leaves the version, which recovery links
    _point(path, version)


def publish(path: str | os.PathLike, build: Callable[[Path], object]) -> Path:
    """Build a new version of the checkpoint ``path`` with ``build(folder)`` and make ``path`` name it atomically
    (see the module's docstring); the old version is removed once nothing names it."""
    path = Path(path)
    store = path.parent / STORE
    store.mkdir(parents=True, exist_ok=True)
    if path.is_dir() and not path.is_symlink():
        _adopt(path)
    old = _target(path)
    n = _next_number(store)
    tmp, version = store / f".{path.name}.{n}.tmp{os.getpid()}", store / f"{path.name}.{n}"
    try:
        tmp.mkdir()
        build(tmp)
        _fsync_dir(tmp)
        os.rename(tmp, version)
        _fsync_dir(store)
        _point(path, version)
    except BaseException:
        _discard(tmp)
        _discard(path.with_name(f".{path.name}.link{os.getpid()}"))
        if _target(path) != version:
            _discard(version)
        raise
    if old is not None and old != version and old.parent == store:
        _discard(old)
    return path


def _complete(folder: Path) -> bool:
    return (folder / "model.safetensors").is_file() and (folder / "config.json").is_file()


def _recover_old_scheme(run: Path, notes: list[str]) -> None:
    """The pre-symlink scheme's leftovers (``.<name>.tmp<pid>`` / ``.<name>.old<pid>``): a missing ``last`` or
    ``best`` taken from the new copy (complete once ``trainer_state.json`` is in), else the old, the rest removed;
    a plain folder adopted into the store."""
    for name in ("last", "best"):
        path = run / name
        leftovers = sorted(run.glob(f".{name}.tmp*")) + sorted(run.glob(f".{name}.old*"))
        if not path.exists() and not path.is_symlink():
            for cand in leftovers:
                if cand.is_dir() and _complete(cand) and (cand / "trainer_state.json").is_file():
                    os.rename(cand, path)
                    notes.append(f"{path}: recovered from {cand.name}")
                    break
        for cand in leftovers:
            if cand.exists():
                _discard(cand)
                notes.append(f"{run}: removed {cand.name} (an interrupted save)")
        if path.is_dir() and not path.is_symlink():
            _adopt(path)


def _store_versions(run: Path, store: Path, notes: list[str]) -> dict[str, list[tuple[int, Path]]]:
    """The complete versions in ``store`` by checkpoint name; anything else there is removed."""
    versions: dict[str, list[tuple[int, Path]]] = {}
    for entry in store.iterdir():
        m = _VERSION.match(entry.name)
        if m and entry.is_dir() and _complete(entry):
            versions.setdefault(m["name"], []).append((int(m["n"]), entry))
        else:
            _discard(entry)
            notes.append(f"{run}: removed {STORE}/{entry.name} (an interrupted save)")
    return versions


def recover_checkpoints(run: str | os.PathLike) -> list[str]:
    """Repair what a killed save left in ``run`` (see the module's docstring); returns one note per repair."""
    run = Path(run)
    notes: list[str] = []
    if not run.is_dir():
        return notes
    _recover_old_scheme(run, notes)
    for link in run.glob(".*.link*"):
        _discard(link)
    store = run / STORE
    if not store.is_dir():
        return notes
    versions = _store_versions(run, store, notes)
    keep = set()
    for name, found in versions.items():
        path = run / name
        target = _target(path)
        if target is None or not target.is_dir():
            if path.exists() and not path.is_symlink():
                continue  # not ours
            target = max(found)[1]
            _point(path, target)
            notes.append(f"{path}: recovered, now {STORE}/{target.name}")
        keep.add(target.resolve())
    for found in versions.values():
        for _, entry in found:
            if entry.resolve() not in keep:
                _discard(entry)
    return notes


def save_checkpoint(
    path: str | os.PathLike,
    model,
    optimizer,
    trainer_state: dict,
    extra_tensors: dict[str, torch.Tensor] | None = None,
    same_weights_as: Path | None = None,
) -> Path:
    """Write a checkpoint atomically (see the module's docstring); ``trainer_state`` must be JSON-serialisable.
    ``optimizer`` None leaves the moments out; ``same_weights_as`` names a checkpoint holding this model's weights.
    RunFault, with nothing written, when a tensor to save is not finite."""
    path = Path(path)
    tensors, meta = ({}, None) if optimizer is None else _flatten_optimizer(optimizer.state_dict())
    bad = (
        nonfinite_tensors(model.state_dict())
        + nonfinite_tensors(tensors, "optimizer ")
        + nonfinite_tensors(extra_tensors or {})
    )
    if bad:
        more = f" and {len(bad) - 3} more" if len(bad) > 3 else ""
        raise RunFault(f"{path}: not written: non-finite values (NaN/inf) in {', '.join(bad[:3])}{more}")
    rng_t, rng_m = rng_state()
    tensors.update(rng_t)
    tensors.update(extra_tensors or {})
    tensor_bytes = save_bytes(tensors)
    state = dict(trainer_state, optimizer=meta, rng=rng_m)
    json.dumps(state)  # not serialisable: fails here, before anything is written
    shared = Path(same_weights_as) if same_weights_as is not None else None

    def build(folder: Path) -> None:
        if shared is not None and (shared / "model.safetensors").exists():
            for name in ("model.safetensors", "config.json"):
                link_or_copy(shared / name, folder / name)
        else:
            model.save_pretrained(folder)
        _write(folder / "optimizer.safetensors", tensor_bytes)
        digests = {name: file_sha256(folder / name) for name in CHECKED}  # checked on load (models.io)
        state_bytes = json.dumps(dict(state, sha256=digests), indent=1).encode("utf-8")
        _write(folder / DIGESTS_FILE, state_bytes)  # last: a folder with it is complete

    return publish(path, build)


STATE_KEYS = ("iter", "sampler", "scheduler", "rng")
# why a run ended, as its trainer_state.json records it (trainer.FINISHED_BY, held equal by tests/test_reliability8.py:
# the trainer imports this module, not the reverse)
FINISHED_REASONS = ("iters", "time_budget", "plateau")


def state_problem(state: dict) -> str | None:
    """What is wrong with a trainer state's fields that a resume or a finished run's line reads back (``iter``,
    ``best``, ``finished``, ``finished_by``), None when nothing: before, a ``best`` at iteration -1 was printed
    "best at iter -1", a ``best`` of a string was a traceback, an ``iter`` of a million in a run of 2 was "1000000
    iterations"."""
    it = state["iter"]
    if type(it) is not int or it < 0:  # before, iter -1 trained 3 iterations of 2 silently
        return f"iter {it!r}: expected the count of iterations done, an integer >= 0"
    recipe = state.get("train_config")
    iters = recipe.get("iters") if isinstance(recipe, dict) else None
    if type(iters) is int and it > iters:  # a fitted schedule ends before cfg.iters, never after
        return f"iter {it}: more than the {iters} iterations its train_config runs"
    best = state.get("best")
    if best is not None:
        ok = (
            isinstance(best, dict)
            and type(best.get("iter")) is int
            and 0 <= best["iter"] <= it
            and isinstance(best.get("score"), list)
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in best["score"])
            and isinstance(best.get("metrics"), dict)
        )
        if not ok:
            return f"best {best!r:.80}: expected null or {{iter, score, metrics}} of an iteration in [0, {it}]"
    if "finished" in state and not isinstance(state["finished"], bool):
        return f"finished {state['finished']!r}: expected true or false"
    why = state.get("finished_by")
    if why is not None and why not in FINISHED_REASONS:
        return f"finished_by {why!r}: expected null or one of {', '.join(FINISHED_REASONS)}"
    return None


def load_checkpoint(path: str | os.PathLike, optimizer=None, restore_rng: bool = True) -> tuple[dict, dict]:
    """Restore optimizer and RNG states from a checkpoint; returns (trainer_state, extra tensors). A file that
    cannot be read, is malformed or holds a non-finite tensor is a DataError naming it."""
    from safetensors import SafetensorError

    path = Path(path)
    state_file, tensor_file = path / "trainer_state.json", path / "optimizer.safetensors"
    if not state_file.exists() or not tensor_file.exists():
        raise DataError(path, "not a training checkpoint (trainer_state.json / optimizer.safetensors missing)")
    state = read_json(state_file)
    if not isinstance(state, dict) or any(k not in state for k in STATE_KEYS):
        raise DataError(state_file, f"not a trainer state (needs {', '.join(STATE_KEYS)})")
    problem = state_problem(state)
    if problem:
        raise DataError(state_file, problem)
    try:
        with open(tensor_file, "rb") as fh:
            tensors = load_bytes(fh.read())
    except (SafetensorError, OSError, ValueError) as exc:
        raise DataError(tensor_file, f"cannot read safetensors: {exc}") from None
    bad = nonfinite_tensors(tensors)
    if bad:
        raise DataError(tensor_file, f"non-finite values (NaN/inf) in tensor {bad[0]}")
    check_digests(path, CHECKED)  # every file as it was saved (a checkpoint older than the digests: unchecked)
    if optimizer is not None and state.get("optimizer") is not None:
        try:
            optimizer.load_state_dict(_unflatten_optimizer(tensors, state["optimizer"]))
        except (KeyError, ValueError, TypeError, AttributeError, RuntimeError) as exc:
            raise DataError(tensor_file, f"optimizer state does not fit this model/trainer_state.json: {exc}") from None
    if restore_rng:
        try:
            set_rng_state(tensors, state["rng"])
        except (KeyError, ValueError, TypeError, IndexError, RuntimeError) as exc:
            raise DataError(state_file, f"bad RNG state: {exc}") from None
    extra = {k: v for k, v in tensors.items() if not k.startswith(("state.", "rng."))}
    return state, extra
