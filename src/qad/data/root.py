"""The data root a run reads: a directory in the release layout, or the built-in world."""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError


def resolve_data_root(arg: str | None) -> Path:
    """The data root named on the command line, or the built-in world (built once, cached)."""
    if arg is None:
        try:
            from .world import default_world_root
        except ImportError:
            raise ConfigError("no --data-root given and the built-in world is not available") from None
        return default_world_root()
    root = Path(arg)
    if not root.is_dir():
        raise ConfigError(f"--data-root {root}: not a directory")
    if not (root / "connectivity").is_dir():
        raise ConfigError(f"--data-root {root}: has no connectivity/ folder (see README: dataset-root layout)")
    return root
