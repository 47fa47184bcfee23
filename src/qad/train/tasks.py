"""Task adapters: what differs between datasets (loader, expert, selection metric), nothing more."""

from __future__ import annotations

from dataclasses import dataclass

from ..errors import ConfigError


@dataclass(frozen=True)
class TaskAdapter:
    """A dataset's differences: its annotation loader name, expert policy, checkpoint-selection keys,
    the rollout length limit, and whether it grounds a target object."""

    name: str
    expert: str = "spl"
    select_keys: tuple[str, ...] = ("spl", "sr")
    max_steps: int = 15
    grounding: bool = False
    pretrain_tasks: tuple[str, ...] = ("mlm", "sap")


TASKS = {
    "r2r": TaskAdapter("r2r"),
    "r4r": TaskAdapter("r4r", expert="spl"),
    "rxr": TaskAdapter("rxr", expert="ndtw", select_keys=("ndtw", "sdtw"), max_steps=28),
    "reverie": TaskAdapter("reverie", grounding=True, pretrain_tasks=("mlm", "sap", "og")),
    "soon": TaskAdapter("soon", grounding=True, max_steps=20, pretrain_tasks=("mlm", "sap", "og")),
}


def get_task(name: str) -> TaskAdapter:
    try:
        return TASKS[name]
    except KeyError:
        raise ConfigError(f"unknown dataset {name!r}; choose from {', '.join(TASKS)}") from None
