"""The frozen teacher's outputs in teacher-forced distillation, computed once and reused every epoch.

In a teacher-forced rollout the expert's actions drive every agent along its reference path, so the teacher (in
eval mode, no dropout) scores states that depend only on the episode and the step: its outputs at step k of an
episode are the same at every epoch. ``TeacherCache`` keeps them, per episode, for what the distillation losses
read from the teacher (``distill.distillation_terms``): the query slots ``q_local``/``q_global`` NTD matches, the
fused action scores and their mask the policy KL uses, and the object scores/mask of the grounding KL.

What each input of the teacher depends on, checked:
- panorama features: a FeatureStore is fixed; a ``FeatureMix`` (``--view-features A B ...``, EnvEdit) draws a file
  per training episode at every reset, so a run with one keeps the teacher online (``cache_refusal``);
- the instruction: the episode's own tokens (one instruction per episode; ``blind`` blanks it before training);
  in distill-pretrain the masked (MLM) text is the student's alone, the teacher reads the unmasked ids;
- the map: built by the teacher from its own panorama encodings along the reference path, deterministic;
- the step: teacher forcing's states; in distill-pretrain the prefix cut drawn per iteration, which is part of the
  key (``episode@cut``), so an entry serves every later draw of the same cut;
- dropout: the teacher is frozen in eval mode; autocast (``amp``/``amp_cpu``) is part of the key.
Student-driven rollouts (DAgger's sampled rollout) visit states that depend on the student: the teacher runs
online there, never from the cache; so does MAGIC-style distillation (it reads attention maps, not cached).

Keys: the teacher's weight digest (sha256 over its tensors) and config, the stage, ``max_steps``, the autocast
mode, the storage dtype, the data root with the size and mtime of its feature files and of every connectivity
file, the tokenizer; then per entry the episode (its id, scan, path, heading, instruction, goals, object). A change
to any of them misses and recomputes. Entries live in memory (a dict) or on disk under qad's cache
(``cache_dir()/teacher/<key>/``, one safetensors file per entry, written atomically); the query slots in
``float16`` (the default; ``float32`` keeps them exact), the scores in ``float32``. ``estimate_bytes`` sizes the
whole training split up front; ``open_cache`` refuses one that does not fit, in one line.

Misses are filled online: an iteration with any uncached episode runs the teacher beside the student as before
(its outputs are the losses' targets, so the first epoch computes exactly what the online teacher would) and
stores the missing episodes; the next epochs read the cache and skip the teacher's forward pass.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..errors import ConfigError
from .config import TEACHER_CACHE_MODES as CACHE_MODES

FORMAT = 1  # bump when the stored layout changes: old folders then miss
MEMORY_SHARE = 0.25  # "auto" keeps a cache in memory when it takes at most this share of the memory available
DISK_HEADROOM = 0.9  # and refuses a disk cache above this share of the free disk
OBJ_WIDTH_GUESS = 64  # object tokens per step assumed by the estimate for goal-oriented tasks


@dataclass
class TeacherStep:
    """The teacher's outputs of one step for a batch, as the distillation losses read them (a NavOutputs' fields)."""

    q_local: torch.Tensor | None
    q_global: torch.Tensor | None
    fused_logits: torch.Tensor
    fused_mask: torch.Tensor
    obj_logits: torch.Tensor
    obj_mask: torch.Tensor


def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def weight_digest(model: torch.nn.Module) -> str:
    """sha256 over a model's tensors (names, dtypes, shapes and bytes), in name order."""
    h = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def _stat(path) -> list:
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return [str(p), None]
    return [str(p.resolve()), st.st_size, st.st_mtime_ns]


def data_identity(data, episodes) -> dict:
    """What the teacher reads besides its weights: the root, feature files, graphs of the episodes' scans, tokenizer."""
    features = getattr(data, "features", None)
    objects = getattr(data, "objects", None)
    conn = Path(data.root) / "connectivity"
    tok = data.tokenizer
    return {
        "root": str(Path(data.root).resolve()),
        "features": _stat(features.path) if features is not None else None,
        "objects": _stat(objects.path) if objects is not None else None,
        "graphs": [_stat(conn / f"{scan}_connectivity.json") for scan in sorted({ep.scan for ep in episodes})],
        "tokenizer": [type(tok).__name__, getattr(tok, "vocab_size", None), str(getattr(tok, "path", ""))],
    }


def episode_key(ep) -> str:
    return _sha(
        [ep.instr_id, ep.dataset, ep.scan, list(ep.path), float(ep.heading), ep.instruction, ep.goals, ep.obj_id]
    )[:32]


def cache_refusal(data, teacher) -> str | None:
    """Why the teacher's inputs are not fixed per episode in this run (the cache is then off), or None."""
    if hasattr(data.features, "for_episode"):
        return "view-feature augmentation draws a feature file per episode and reset"
    if teacher.training:
        return "the teacher is in training mode (dropout)"
    if getattr(teacher.config, "interaction", "qad") == "dense" or not getattr(teacher.config, "use_nqg", True):
        return "the teacher has no navigable query slots"
    return None


def steps_of(ep, max_steps: int) -> int:
    """Decision steps of a teacher-forced rollout of ``ep``: one per path node (the last one stops), at most
    ``max_steps``."""
    return min(len(ep.path), max_steps)


def estimate_bytes(teacher_config, episodes, graphs, max_steps: int, dtype=torch.float16, cuts: bool = False) -> int:
    """Bytes of the entries of ``episodes``: per step the query slots (``dtype``), the fused scores (``float32``) and
    mask of the map's rows (1 + the nodes seen along the path so far: visited ones and their neighbours), and for
    goal-oriented data ``OBJ_WIDTH_GUESS`` object scores. ``cuts``: distill-pretrain's entries, one per prefix."""
    slots = (teacher_config.num_local_queries + teacher_config.num_global_queries) * teacher_config.hidden_size
    per_slot = torch.empty((), dtype=dtype).element_size()
    total = 0
    for ep in episodes:
        graph = graphs[ep.scan]
        seen: set[int] = set()
        widths = []
        for node in ep.path[: steps_of(ep, max_steps)]:
            i = graph.idx(node)
            seen.add(i)
            seen.update(graph.adjacency[i])
            widths.append(1 + len(seen))
        if cuts:  # one entry per cut: a single step each, at that prefix's width
            total += sum(slots * per_slot + 5 * (w + OBJ_WIDTH_GUESS * (ep.obj_id is not None)) for w in widths)
        else:  # one entry per episode: every step at the episode's widest
            width = max(widths, default=1) + OBJ_WIDTH_GUESS * (ep.obj_id is not None)
            total += len(widths) * (slots * per_slot + 5 * width)
    return total


def _gib(n: float) -> str:
    return f"{n / 2**30:.2f} GiB"


class TeacherCache:
    """Per-entry teacher outputs under one key (see the module docstring); ``memory`` or ``disk`` (``folder``)."""

    def __init__(self, key: str, mode: str = "memory", dtype=torch.float16, folder: Path | None = None):
        if mode not in ("memory", "disk"):
            raise ConfigError(f"teacher cache mode {mode!r} (memory or disk)")
        self.key, self.mode, self.dtype = key, mode, dtype
        self.folder = folder
        self._mem: dict[str, dict[str, torch.Tensor]] = {}
        self.hits = self.misses = 0
        self.estimate: int | None = None

    # ------------------------------------------------------------------ storage
    def _path(self, name: str) -> Path:
        assert self.folder is not None
        return self.folder / f"{name}.safetensors"

    def get(self, name: str) -> dict[str, torch.Tensor] | None:
        if self.mode == "memory":
            return self._mem.get(name)
        path = self._path(name)
        if not path.exists():
            return None
        from safetensors.torch import load

        return load(path.read_bytes())

    def put(self, name: str, entry: dict[str, torch.Tensor]) -> None:
        if self.mode == "memory":
            self._mem[name] = entry
            return
        from safetensors.torch import save

        from ..paths import atomic_write_bytes

        atomic_write_bytes(self._path(name), save({k: v.contiguous() for k, v in entry.items()}))

    def __len__(self) -> int:
        if self.mode == "memory":
            return len(self._mem)
        return sum(1 for _ in self.folder.glob("*.safetensors")) if self.folder and self.folder.exists() else 0

    def stats(self) -> dict:
        return {"teacher_cache_hits": self.hits, "teacher_cache_misses": self.misses}

    # ------------------------------------------------------------------ entries
    def _row(self, outs, b: int) -> dict[str, torch.Tensor]:
        """Row ``b`` of a batch's step outputs: slots in the storage dtype, scores trimmed to the last valid one."""
        row: dict[str, torch.Tensor] = {}
        for name in ("q_local", "q_global"):
            q = getattr(outs, name)
            if q is not None:
                row[name] = q[b].detach().to("cpu", self.dtype)
        for logits, mask in (("fused_logits", "fused_mask"), ("obj_logits", "obj_mask")):
            m = getattr(outs, mask)[b].detach().cpu()
            valid = m.nonzero()
            width = int(valid[-1]) + 1 if len(valid) else 0
            row[mask] = m[:width].clone()
            row[logits] = getattr(outs, logits)[b, :width].detach().to("cpu", torch.float32).masked_fill(~row[mask], 0)
        return row

    @staticmethod
    def _stack(rows: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """Steps ``[T, ...]`` of one entry, the scores padded to the widest step."""
        entry: dict[str, torch.Tensor] = {}
        for name in rows[0]:
            parts = [r[name] for r in rows]
            if name.endswith(("_logits", "_mask")):
                width = max(p.shape[0] for p in parts)
                padded = torch.zeros((len(parts), width), dtype=parts[0].dtype)
                for k, p in enumerate(parts):
                    padded[k, : p.shape[0]] = p
                entry[name] = padded
            else:
                entry[name] = torch.stack(parts)
        return entry

    def fetch(self, names: list[str]) -> list[dict[str, torch.Tensor] | None]:
        """The entries of ``names`` (None where missing), counted as hits and misses."""
        entries = [self.get(name) for name in names]
        missing = sum(e is None for e in entries)
        self.hits, self.misses = self.hits + len(names) - missing, self.misses + missing
        return entries

    def store_rollout(self, names: list[str], steps) -> None:
        """Store the teacher's outputs of a teacher-forced rollout (``steps``: ``(outputs, active [B])`` per step)
        for every episode of ``names`` not cached yet, over the steps where it was active."""
        for b, name in enumerate(names):
            if self.get(name) is not None:
                continue
            rows = [self._row(outs, b) for outs, active in steps if bool(active[b])]
            if rows:
                self.put(name, self._stack(rows))

    def store_rows(self, names: list[str], outs, rows: list[int]) -> None:
        """Store row ``rows[i]`` of one step's batch outputs ``outs`` as the one-step entry ``names[i]``."""
        for name, b in zip(names, rows):
            self.put(name, self._stack([self._row(outs, b)]))

    @staticmethod
    def step(entries: list[dict[str, torch.Tensor]], k: int, like, active, device) -> TeacherStep:
        """The batch's teacher outputs at step ``k`` from its entries, shaped like the student's ``like`` (its
        score widths; slots keep the teacher's width); rows past an entry's last step (inactive agents) are zeros
        with no valid score. Slots come back as ``float32``."""
        B = len(entries)
        fields: dict[str, torch.Tensor | None] = {}
        for name in ("q_local", "q_global"):
            first = entries[0].get(name)
            if first is None:
                fields[name] = None
                continue
            q = torch.zeros((B, *first.shape[1:]), dtype=torch.float32)
            for b, e in enumerate(entries):
                if k < e[name].shape[0]:
                    q[b] = e[name][k].float()
            fields[name] = q.to(device)
        for logits, mask in (("fused_logits", "fused_mask"), ("obj_logits", "obj_mask")):
            width = getattr(like, logits).shape[-1]
            lg = torch.zeros((B, width), dtype=torch.float32)
            mk = torch.zeros((B, width), dtype=torch.bool)
            for b, e in enumerate(entries):
                if k >= e[mask].shape[0]:
                    continue
                row_m, row_l = e[mask][k], e[logits][k]
                if bool(row_m[width:].any()):
                    raise ConfigError(
                        f"teacher cache: a cached {mask} is wider ({row_m.shape[0]}) than the student's ({width}) at "
                        f"step {k}: the cache does not match these rollouts (delete it or set teacher_cache 'off')"
                    )
                n = min(width, row_m.shape[0])
                lg[b, :n], mk[b, :n] = row_l[:n], row_m[:n]
            fields[logits], fields[mask] = lg.to(device), mk.to(device)
        for b, e in enumerate(entries):
            if bool(active[b]) and k >= e["fused_mask"].shape[0]:
                raise ConfigError(
                    f"teacher cache: an agent is active at step {k} past its cached {e['fused_mask'].shape[0]} "
                    "steps: the cache does not match these rollouts"
                )
        return TeacherStep(**fields)  # type: ignore[arg-type]


def cache_key(teacher, data, episodes, *, stage: str, max_steps: int, autocast: str, dtype) -> str:
    """The key of one run's cache: everything its entries depend on beside the episode (module docstring)."""
    return _sha(
        {
            "format": FORMAT,
            "stage": stage,
            "teacher": weight_digest(teacher),
            "teacher_config": dataclasses.asdict(teacher.config),
            "data": data_identity(data, episodes),
            "max_steps": max_steps,
            "autocast": autocast,
            "dtype": str(dtype),
            "torch": torch.__version__,
        }
    )[:24]


def open_cache(
    mode: str,
    teacher,
    data,
    episodes,
    *,
    stage: str,
    max_steps: int,
    autocast: str,
    device: str = "cpu",
    dtype=torch.float16,
) -> TeacherCache | None:
    """The cache of a run (None for ``off`` or where ``cache_refusal`` says the teacher's inputs are not fixed):
    ``auto`` keeps it in memory when its estimate takes at most ``MEMORY_SHARE`` of the memory available, else on
    disk; a cache that fits neither (or not the one asked for) is refused with a ConfigError, in one line."""
    if mode not in CACHE_MODES:
        raise ConfigError(f"teacher_cache {mode!r}: one of {', '.join(CACHE_MODES)}")
    if mode == "off" or cache_refusal(data, teacher) is not None:
        return None
    from ..paths import cache_dir
    from .memory import available_bytes

    need = estimate_bytes(teacher.config, episodes, data.graphs, max_steps, dtype, cuts=stage == "distill-pretrain")
    key = cache_key(teacher, data, episodes, stage=stage, max_steps=max_steps, autocast=autocast, dtype=dtype)
    folder = cache_dir() / "teacher" / key
    memory = available_bytes("cpu")
    disk_free = shutil.disk_usage(folder.parent if folder.parent.exists() else cache_dir()).free
    fits_memory = memory is None or need <= MEMORY_SHARE * memory
    if mode == "auto":
        mode = "memory" if fits_memory else "disk"
    if mode == "memory" and not fits_memory:
        raise ConfigError(
            f"teacher cache: {len(episodes)} episodes need about {_gib(need)}, more than "
            f"{MEMORY_SHARE:.0%} of the {_gib(memory or 0)} of memory available: set teacher_cache 'disk' or 'off'"
        )
    if mode == "disk" and need > DISK_HEADROOM * disk_free:
        raise ConfigError(
            f"teacher cache: {len(episodes)} episodes need about {_gib(need)} on disk, {_gib(disk_free)} free at "
            f"{folder.parent}: free some space, set $QAD_CACHE elsewhere or set teacher_cache 'off'"
        )
    cache = TeacherCache(key, mode, dtype, folder if mode == "disk" else None)
    if mode == "disk":
        folder.mkdir(parents=True, exist_ok=True)
    cache.estimate = need
    return cache


def cache_summary(cache: TeacherCache | None, why_not: str | None = None) -> dict:
    """What a run records about its cache (the trainer's log): on or off, where, its key and estimated size."""
    if cache is None:
        return {"teacher_cache": "off", **({"teacher_cache_why_off": why_not} if why_not else {})}
    out: dict[str, Any] = {
        "teacher_cache": cache.mode,
        "teacher_cache_key": cache.key,
        "teacher_cache_estimate_mb": round((cache.estimate or 0) / 2**20, 1),
        "teacher_cache_dtype": str(cache.dtype).replace("torch.", ""),
    }
    if cache.folder is not None:
        out["teacher_cache_folder"] = str(cache.folder)
    return out


def for_trainer(trainer, teacher, stage: str, dtype=torch.float16, online: str | None = None) -> TeacherCache | None:
    """The cache of ``trainer``'s run for ``teacher`` in ``stage`` (``distill`` or ``distill-pretrain``) as its
    ``teacher_cache`` field asks, or None (``online``: why this stage keeps the teacher online anyway); the run's
    log records which (``cache_summary``)."""
    cfg = trainer.cfg
    why = "teacher_cache off" if cfg.teacher_cache == "off" else online or cache_refusal(trainer.data, teacher)
    cache = None
    if why is None:
        autocast = f"device={trainer.device} amp={cfg.amp} amp_cpu={cfg.amp_cpu}"
        cache = open_cache(
            cfg.teacher_cache,
            teacher,
            trainer.data,
            trainer.train_eps,
            stage=stage,
            max_steps=cfg.max_steps,
            autocast=autocast,
            dtype=dtype,
        )
    trainer.log({"iter": trainer.iter, "stage": stage, **cache_summary(cache, why)})
    return cache
