"""Flags shared by the subcommands, and the resolution of ``--data-root``."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..errors import ConfigError

DATASET_CHOICES = ("r2r", "reverie", "soon", "rxr", "r4r")


def add_data_args(p: argparse.ArgumentParser, split: str | None = "val_unseen", dataset: bool = True) -> None:
    p.add_argument("--data-root", metavar="DIR", default=None,
                   help="dataset root (connectivity/, R2R/, REVERIE/, features/); default: the built-in world")
    if dataset:
        p.add_argument("--dataset", choices=DATASET_CHOICES, default="r2r", help="annotation set (default r2r)")
    if split is not None:
        p.add_argument("--split", default=split, metavar="NAME", help=f"split to use (default {split})")


def add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")


def add_feature_args(p: argparse.ArgumentParser) -> None:
    """``--view-features`` / ``--object-features``: feature files of any name (docs/features.md)."""
    p.add_argument("--view-features", metavar="FILE", default=None,
                   help="view features [36, D] per <scan>_<viewpoint> (HDF5, any name, e.g. DUET's "
                   "pth_vit_base_patch16_224_imagenet.hdf5); default: the root's features/views.h5, else built "
                   "from its object boxes; a run's recorded file on --resume/predict")
    p.add_argument("--object-features", metavar="FILE", default=None,
                   help="object features (REVERIE layout, or SOON's with bboxes) per <scan>_<viewpoint>; default: "
                   "the root's features/objects.h5, else built from its object boxes")


def resolve_data_root(arg: str | None) -> Path:
    """The data root named on the command line, or the built-in world (built once, cached)."""
    if arg is None:
        try:
            from ..data.world import default_world_root
        except ImportError:
            raise ConfigError("no --data-root given and the built-in world is not available") from None
        return default_world_root()
    root = Path(arg)
    if not root.is_dir():
        raise ConfigError(f"--data-root {root}: not a directory")
    if not (root / "connectivity").is_dir():
        raise ConfigError(f"--data-root {root}: has no connectivity/ folder (see README: dataset-root layout)")
    return root
