"""The built-in world: synthetic houses written as a data root in the real release formats.

``build_world(out_dir, seed, size)`` writes connectivity graphs, REVERIE boxes and R2R, REVERIE, RxR and
SOON annotations that the ordinary readers load; ``default_world_root()`` is the one used when a
command gets no ``--data-root``.
"""

from .build import (
    SIZES,
    WORLD_VERSION,
    build_world,
    default_world_root,
    read_manifest,
    world_houses,
    world_name,
    world_root,
)

__all__ = [
    "SIZES",
    "WORLD_VERSION",
    "build_world",
    "default_world_root",
    "read_manifest",
    "world_houses",
    "world_name",
    "world_root",
]
