"""Will a batch fit in memory? Measured on small probe steps before the run allocates the real one.

A training step's memory grows linearly with its batch (activations of every rollout step are kept for the
backward pass). ``check_batch_memory`` runs the step function once to warm up, then on ``PROBE_SIZES`` episodes,
reads the peak resident memory after each (Linux: ``VmHWM`` of ``/proc/self/status``, reset through
``/proc/self/clear_refs``; CUDA: the allocator's peak), extrapolates to the configured batch and refuses one that
would not fit in the memory available now, with one line, before the step that would have been killed. The probes
leave no trace: gradients are dropped, the optimizer is not stepped and every random state is restored. Small
batches are not probed (``PROBE_FROM``), and where peak memory cannot be read nothing is checked.

Measured on the small built-in world (``student-small``, 2026-12-18): about 23 MiB an episode, so the 1080-episode
batch of ``--batch-size 100000`` (capped at the split) is refused at 23.9 GiB where it used to be killed at 24 GiB.
"""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import torch

from ..errors import ConfigError

PROBE_SIZES = (4, 16)  # after a warm-up step on the first one (first calls allocate for good)
PROBE_FROM = 32  # batches below this are not probed
HEADROOM = 0.9  # the share of the available memory a run may plan to use


def _peak_bytes(device: str) -> int | None:
    if device.startswith("cuda"):
        return int(torch.cuda.max_memory_allocated(device))
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _reset_peak(device: str) -> bool:
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats(device)
        return True
    try:
        Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current resident size
        return True
    except OSError:
        return False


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


def _probe(step, episodes: list, device: str) -> int | None:
    """Peak memory of one step on ``episodes`` above the memory in use before it."""
    if not _reset_peak(device):
        return None
    before = _peak_bytes(device)
    loss, _ = step(episodes, 0)
    if torch.is_tensor(loss) and loss.requires_grad:
        loss.backward()
    after = _peak_bytes(device)
    return None if before is None or after is None else max(0, after - before)


def check_batch_memory(trainer, batch_size: int) -> int | None:
    """Refuse (ConfigError) a batch whose step would need more memory than is available; returns the estimate in
    bytes (None when not probed)."""
    episodes = trainer.train_eps
    if batch_size < PROBE_FROM or len(episodes) < max(PROBE_SIZES):
        return None
    states = (random.getstate(), np.random.get_state(), torch.get_rng_state(), trainer.gen.get_state())
    cuda_states = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
    trainer.model.train()
    try:
        _probe(trainer.step_fn, episodes[: PROBE_SIZES[0]], trainer.device)  # warm-up: one-time allocations
        trainer.optimizer.zero_grad(set_to_none=True)
        peaks = []
        for size in PROBE_SIZES:
            peak = _probe(trainer.step_fn, episodes[:size], trainer.device)
            trainer.optimizer.zero_grad(set_to_none=True)
            if peak is None:
                return None
            peaks.append(peak)
    finally:
        random.setstate(states[0])
        np.random.set_state(states[1])
        torch.set_rng_state(states[2])
        trainer.gen.set_state(states[3])
        if cuda_states is not None:
            torch.cuda.set_rng_state_all(cuda_states)
    # memory the allocator kept from earlier steps absorbs part of a probe's growth, so take the larger of the slope
    # and the larger probe's mean per episode (which also counts the step's fixed part: an overestimate)
    per_episode = max((peaks[1] - peaks[0]) / (PROBE_SIZES[1] - PROBE_SIZES[0]), peaks[1] / PROBE_SIZES[1])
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
