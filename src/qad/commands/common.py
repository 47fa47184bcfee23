"""Flags shared by the subcommands, and the resolution of ``--data-root``."""

from __future__ import annotations

import argparse
import math

from ..data.root import resolve_data_root  # noqa: F401  (the commands' --data-root)

DATASET_CHOICES = ("r2r", "reverie", "soon", "rxr", "r4r")


# argparse ``type=`` functions for numeric flags: a bad value is argparse's one-line error (exit code 2).
def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def _finite(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a finite number")
    return value


def int_at_least(lo: int):
    """The ``type=`` of an integer flag >= ``lo``."""

    def parse(text: str) -> int:
        value = _int(text)
        if value < lo:
            raise argparse.ArgumentTypeError(f"{value}: expected an integer >= {lo}")
        return value

    return parse


def int_between(lo: int, hi: int):
    """The ``type=`` of an integer flag in [``lo``, ``hi``]."""

    def parse(text: str) -> int:
        value = _int(text)
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"{value}: expected an integer in [{lo}, {hi}]")
        return value

    return parse


MAX_RESAMPLES = 1_000_000  # bootstrap resamples of a paired comparison: beyond, hours of work for no better interval


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return int_at_least(1)(text)


def nonnegative_int(text: str) -> int:
    """An integer >= 0."""
    return int_at_least(0)(text)


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text}: expected a finite number > 0")
    return value


def nonnegative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text}: expected a finite number >= 0")
    return value


def unit_float(text: str) -> float:
    """A finite number in [0, 1]."""
    value = _finite(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"{text}: expected a number in [0, 1]")
    return value


def seed_int(text: str) -> int:
    """A random seed: an integer in [0, 2**32 - 1] (numpy's range)."""
    value = _int(text)
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"{value}: expected an integer in [0, 4294967295]")
    return value


def device_name(text: str) -> str:
    """A ``--device``: ``cpu``, ``cuda`` or ``cuda:N`` (before, ``--device banana`` was a torch traceback, or taken
    without a word by a command that does not use it); whether that CUDA device is there is checked where a model is
    placed on it (``train.runs.require_device``)."""
    import re

    if not re.fullmatch(r"cpu|cuda(:[0-9]{1,3})?", text):
        raise argparse.ArgumentTypeError(f"{text!r}: expected cpu, cuda or cuda:N")
    return text


def add_data_args(p: argparse.ArgumentParser, split: str | None = "val_unseen", dataset: bool = True) -> None:
    p.add_argument(
        "--data-root",
        metavar="DIR",
        default=None,
        help="dataset root (connectivity/, R2R/, REVERIE/, features/); default: the built-in world",
    )
    if dataset:
        p.add_argument("--dataset", choices=DATASET_CHOICES, default="r2r", help="annotation set (default r2r)")
    if split is not None:
        p.add_argument("--split", default=split, metavar="NAME", help=f"split to use (default {split})")


def add_run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=seed_int, default=0, help="random seed (default 0)")
    p.add_argument("--device", type=device_name, default="cpu", help="cpu or cuda (default cpu)")


def add_feature_args(p: argparse.ArgumentParser, several: bool = False) -> None:
    """``--view-features`` / ``--object-features``: feature files of any name (docs/features.md); ``several``
    (training commands): ``--view-features`` takes one file or more (EnvEdit-style augmentation)."""
    p.add_argument(
        "--view-features",
        metavar="FILE",
        default=None,
        nargs="+" if several else None,
        help="view features [36, D] per <scan>_<viewpoint> (HDF5, any name, e.g. DUET's "
        "pth_vit_base_patch16_224_imagenet.hdf5); default: the root's features/views.h5, else built "
        "from its object boxes; a run's recorded file on --resume/predict"
        + (
            "; several files (e.g. EnvEdit's edited environments): each training episode reads one, "
            "drawn with --seed, validation the first; recorded in run.json"
            if several
            else ""
        ),
    )
    p.add_argument(
        "--object-features",
        metavar="FILE",
        default=None,
        help="object features (REVERIE layout, or SOON's with bboxes) per <scan>_<viewpoint>; default: "
        "the root's features/objects.h5, else built from its object boxes",
    )
