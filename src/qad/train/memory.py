"""Will a batch fit in memory? Measured on small probe steps before the run allocates the real one.

A training step's memory grows linearly with its batch (activations of every rollout step are kept for the
backward pass). ``check_batch_memory`` runs the step function once to warm up, then on ``PROBE_SIZES`` episodes,
measures what each probe step itself allocates, extrapolates to the configured batch and refuses one that would not
fit in the memory available now, with one line, before the step that would have been killed. What a step allocates
is counted by torch, not read from the process: on CUDA the allocator's peak (reset before the step); on the CPU the
bytes of every tensor autograd keeps for the backward pass (``torch.autograd.graph.saved_tensors_hooks``, each
storage once) plus the gradients. The count does not depend on the process's history: a warm process (a pytest
worker, a notebook) whose freed pages the probe reuses measures what a fresh one does (the resident-size peak,
``VmHWM``, read about 0 there). The probes leave no trace: gradients are dropped, the optimizer is not stepped and
every random state is restored. Small batches are not probed (``PROBE_FROM``).

On the small built-in world (``student-small``, DAgger, one CPU thread, 2026-12-19) the probes of 4 and 16 episodes
count 187 and 849 MiB: 55 MiB an episode, so the 1080-episode batch of ``--batch-size 100000`` (capped at the split)
is refused at 58 GiB. (The former measure, the resident peak in a fresh process, read 23 MiB an episode there on
2026-12-18 and about 0 in a warm one; the run it refused was killed at 24 GiB.)
"""

from __future__ import annotations

import contextlib
import random
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError

PROBE_SIZES = (4, 16)  # after a warm-up step on the first one (first calls allocate for good)
PROBE_FROM = 32  # batches below this are not probed
HEADROOM = 0.9  # the share of the available memory a run may plan to use


@contextlib.contextmanager
def random_states_kept(*generators: torch.Generator):
    """Every random state a training step draws from (Python's, numpy's, torch's, CUDA's and ``generators``) as it
    was on entry, restored on exit however the block ends: a probe step leaves no trace in the run."""
    states = (random.getstate(), np.random.get_state(), torch.get_rng_state(), [g.get_state() for g in generators])
    cuda_states = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
    try:
        yield
    finally:
        random.setstate(states[0])
        np.random.set_state(states[1])
        torch.set_rng_state(states[2])
        for generator, state in zip(generators, states[3]):
            generator.set_state(state)
        if cuda_states is not None:
            torch.cuda.set_rng_state_all(cuda_states)


def available_bytes(device: str) -> int | None:
    """Memory a run can still take: free GPU memory, or ``MemAvailable`` of ``/proc/meminfo``."""
    if device.startswith("cuda"):
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _probe(step, episodes: list, device: str, params=()) -> int | None:
    """The memory one step on ``episodes`` allocates: the CUDA allocator's peak above the memory in use before it,
    or (CPU) the bytes of the tensors saved for its backward pass, each storage once, plus its gradients."""
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.max_memory_allocated(device)
        loss, _ = step(episodes, 0)
        if torch.is_tensor(loss) and loss.requires_grad:
            loss.backward()
        return max(0, int(torch.cuda.max_memory_allocated(device)) - int(before))
    storages: dict[int, int] = {}

    def pack(tensor: torch.Tensor) -> torch.Tensor:
        try:
            storage = tensor.untyped_storage()
            storages[storage.data_ptr()] = storage.nbytes()
        except (RuntimeError, NotImplementedError):  # a tensor without storage (sparse, nested): not counted
            pass
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        loss, _ = step(episodes, 0)
    if torch.is_tensor(loss) and loss.requires_grad:
        loss.backward()
    grads = {id(p.grad): p.grad.nbytes for p in params if p.grad is not None}
    return sum(storages.values()) + sum(grads.values())


def check_batch_memory(trainer, batch_size: int) -> int | None:
    """Refuse (ConfigError) a batch whose step would need more memory than is available; returns the estimate in
    bytes (None when not probed)."""
    episodes = trainer.train_eps
    if batch_size < PROBE_FROM or len(episodes) < max(PROBE_SIZES):
        return None
    trainer.model.train()
    with random_states_kept(trainer.gen):
        params = [p for group in trainer.optimizer.param_groups for p in group["params"]]
        _probe(trainer.step_fn, episodes[: PROBE_SIZES[0]], trainer.device, params)  # warm-up: one-time allocations
        trainer.optimizer.zero_grad(set_to_none=True)
        peaks = []
        for size in PROBE_SIZES:
            peak = _probe(trainer.step_fn, episodes[:size], trainer.device, params)
            trainer.optimizer.zero_grad(set_to_none=True)
            if peak is None:
                return None
            peaks.append(peak)
    # the counts do not depend on the process's history, so the slope between the probes is what an episode adds
    # (the larger probe's mean per episode, which also counts the step's fixed part, only if the slope is not > 0)
    slope = (peaks[1] - peaks[0]) / (PROBE_SIZES[1] - PROBE_SIZES[0])
    per_episode = slope if slope > 0 else peaks[1] / PROBE_SIZES[1]
    need = int(peaks[1] + per_episode * (batch_size - PROBE_SIZES[1]))
    free = available_bytes(trainer.device)
    if free is not None and need > HEADROOM * free:
        fits = int(max(1, (HEADROOM * free - peaks[1]) // max(per_episode, 1) + PROBE_SIZES[1]))
        raise ConfigError(
            f"batch size {batch_size} needs about {need / 2**30:.1f} GiB for one step "
            f"({per_episode / 2**20:.0f} MiB an episode, measured), {free / 2**30:.1f} GiB are available "
            f"on {trainer.device}: use --batch-size {min(fits, batch_size - 1)} or less"
        )
    return need
