"""Per-viewpoint feature stores in the standard HDF5 layouts (any file name; DUET's files read as released).

View features: key ``<scan>_<viewpoint>`` holds float ``[36, D]`` (views ordered ``12*e + h``).
Object features: key ``<scan>_<viewpoint>`` holds float ``[n_obj, D]`` with attributes
``directions`` ``[n, 2]`` (absolute heading, elevation of the box centre), ``sizes`` ``[n, 2]``
(w, h in pixels of a 640x480 view) and ``obj_ids`` ``[n]``; a missing key means no objects.

SOON's object files (DUET's ``filtered_butd_bboxes.hdf5``) carry ``bboxes`` ``[n, 4]`` = (x1, y1, x2, y2)
in a 600x600 image instead of ``sizes``. The model's box feature is ``[h/480, w/640, h*w/(480*640)]`` of
``sizes``; SOON's (DUET ``soon/data_utils.py``) is ``[h/600, w/600, h*w/600**2]``, so a ``bboxes`` record is
read as ``sizes = ((x2 - x1) * 640/600, (y2 - y1) * 480/600)``: the model then sees exactly SOON's
normalisation. A record with both attributes uses ``sizes``.

Widths: a store opened with ``dim`` keeps a wider file's first ``dim`` columns (DUET's ViT views are
768 features + 1000 ImageNet logits, read as ``[:, :768]``), saying so in one line on stderr, and
refuses a narrower file with one DataError naming the file and both widths.
"""

from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..errors import DataError
from .geometry import NUM_VIEWS


def feature_key(scan: str, viewpoint: str) -> str:
    return f"{scan}_{viewpoint}"


SOON_IMAGE = 600.0  # SOON's boxes are in a 600x600 image
LOGITS = 1000  # DUET's ViT files append the 1000 ImageNet logits to the features


def note(message: str) -> None:
    """One informational line on stderr."""
    print(message, file=sys.stderr, flush=True)


def first_width(path: str | os.PathLike, objects: bool = False) -> int | None:
    """The feature width (last axis) of a file's first non-empty record, read without loading it; None when
    it holds no records. Raises DataError for a missing or unreadable file."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "feature file not found")
    try:
        with h5py.File(path, "r") as h5:
            for key in h5.keys():
                ds = float_dataset(path, h5, key)
                if ds.ndim != 2:
                    raise DataError(
                        path,
                        f"record has shape {list(getattr(ds, 'shape', []))}, expected a "
                        f"[{'n' if objects else '36'}, D] array",
                        record=key,
                    )
                if ds.shape[0] or not objects:
                    return int(ds.shape[1])
    except OSError as exc:
        raise DataError(path, f"cannot open HDF5: {exc}") from None
    return None


def fit_width(path, width: int, dim: int | None, what: str, wanted: str) -> int:
    """The columns to keep of a ``width``-wide ``what`` file for a model reading ``dim`` (``wanted`` names
    that setting): all when equal or ``dim`` is None, the first ``dim`` with a note when wider; narrower
    raises DataError."""
    if dim is None or width == dim:
        return width
    if width < dim:
        raise DataError(path, f"{what} are {width} wide, narrower than the model's {wanted} {dim}")
    why = f"DUET's layout: {dim} features + {LOGITS} logits" if width == dim + LOGITS else f"the model's {wanted}"
    note(f"{path}: {what} {width} wide, using its first {dim} columns ({why})")
    return dim


def float_dataset(path, h5, key: str):
    """The HDF5 dataset ``key`` of a feature file, which must be an array of floating-point numbers: a group, a
    string array or integer/boolean features (an int8 file reads like all-zero features) are a DataError naming
    the file and the record."""
    ds = h5[key]
    if not isinstance(ds, h5py.Dataset):
        raise DataError(path, f"is an HDF5 {type(ds).__name__.lower()}, not an array of features", record=key)
    if ds.dtype.kind != "f":
        raise DataError(path, f"holds {ds.dtype} values, expected floating-point features", record=key)
    return ds


def _check_views(path, key: str, arr: np.ndarray, dim: int | None) -> np.ndarray:
    if arr.ndim != 2 or arr.shape[0] != NUM_VIEWS or (dim is not None and arr.shape[1] < dim):
        want = f"[36, {dim}]" if dim else "[36, D]"
        raise DataError(path, f"feature has shape {list(arr.shape)}, expected {want}", record=key)
    if not np.isfinite(arr).all():
        raise DataError(path, "feature contains NaN or inf", record=key)
    return arr


class FeatureStore:
    """Read view features ``[36, D]`` from an HDF5 file, all in memory (default) or lazily.

    ``dim`` keeps the first ``dim`` columns of a wider file (e.g. 768 of DUET's 768 + 1000 logits, with a
    note on stderr) and refuses a narrower one (DataError naming both widths).
    """

    def __init__(self, path: str | os.PathLike, in_memory: bool = True, dim: int | None = None):
        self.path = Path(path)
        if not self.path.exists():
            raise DataError(self.path, "feature file not found (build it with `qad features build`)")
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise DataError(self.path, f"cannot open HDF5: {exc}") from None
        keys = list(self._h5.keys())
        if not keys:
            raise DataError(self.path, "feature file holds no viewpoints")
        first = float_dataset(self.path, self._h5, keys[0])
        if len(first.shape) != 2:
            raise DataError(self.path, f"feature has shape {list(first.shape)}, expected [36, D]", record=keys[0])
        self.width = int(first.shape[-1])
        self.dim = fit_width(self.path, self.width, dim, "view features", "img_feat_dim")
        self.keys = set(keys)
        self._mem: dict[str, np.ndarray] | None = None
        if in_memory:
            self._mem = {k: _check_views(self.path, k, self._read(k), self.dim) for k in keys}
            self._h5.close()
            self._h5 = None

    def __contains__(self, key: str) -> bool:
        return key in self.keys

    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        key = feature_key(scan, viewpoint)
        if key not in self.keys:
            raise DataError(self.path, "no feature for this viewpoint", record=key)
        if self._mem is not None:
            return self._mem[key]
        return _check_views(self.path, key, self._read(key), self.dim)

    def _read(self, key: str) -> np.ndarray:
        ds = float_dataset(self.path, self._h5, key)
        if ds.ndim != 2:
            raise DataError(self.path, f"feature has shape {list(ds.shape)}, expected [36, D]", record=key)
        return ds[()][:, : self.dim].astype(np.float32)

    def check_covers(self, scan: str, viewpoints) -> None:
        """Fail now (not mid-run) if any viewpoint of a scan lacks a feature."""
        for vp in viewpoints:
            if feature_key(scan, vp) not in self.keys:
                raise DataError(self.path, "no feature for this viewpoint", record=feature_key(scan, vp))

    def close(self):
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None


@dataclass
class ObjectFeatures:
    """Objects of one viewpoint: ``feats [n, D]``, ``directions [n, 2]``, ``sizes [n, 2]``, ``obj_ids``."""

    feats: np.ndarray
    directions: np.ndarray
    sizes: np.ndarray
    obj_ids: list[str]


def _sizes_from_bboxes(bboxes: np.ndarray) -> np.ndarray:
    """SOON's (x1, y1, x2, y2) in 600x600 -> ``sizes`` (w, h) whose 640x480 box feature equals SOON's."""
    w = (bboxes[:, 2] - bboxes[:, 0]) * (640.0 / SOON_IMAGE)
    h = (bboxes[:, 3] - bboxes[:, 1]) * (480.0 / SOON_IMAGE)
    return np.stack([w, h], axis=1).astype(np.float32)


class ObjectFeatureStore:
    """Read the REVERIE object-feature layout, or SOON's (``bboxes`` for ``sizes``), held in memory.

    ``dim`` keeps a wider file's first ``dim`` columns (with a note) and refuses a narrower one.
    """

    def __init__(self, path: str | os.PathLike, max_objects: int = 20, dim: int | None = None):
        self.path = Path(path)
        if not self.path.exists():
            raise DataError(self.path, "object feature file not found (build it with `qad features build`)")
        self.max_objects = max_objects
        self._mem: dict[str, ObjectFeatures] = {}
        width = first_width(self.path, objects=True)
        self.width = width or 0
        keep = fit_width(self.path, width, dim, "object features", "obj_feat_dim") if width else (dim or 0)
        try:
            h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise DataError(self.path, f"cannot open HDF5: {exc}") from None
        with h5:
            for key in h5.keys():
                ds = float_dataset(self.path, h5, key)
                feats = ds[()].astype(np.float32)
                if feats.ndim != 2 or (len(feats) and feats.shape[1] < keep):
                    raise DataError(
                        self.path, f"objects have shape {list(feats.shape)}, expected [n, {keep}]", record=key
                    )
                feats = feats[:, :keep] if len(feats) else np.zeros((0, keep), np.float32)
                try:
                    dirs = np.asarray(ds.attrs["directions"], dtype=np.float32).reshape(-1, 2)
                    if "sizes" in ds.attrs:
                        sizes = np.asarray(ds.attrs["sizes"], dtype=np.float32).reshape(-1, 2)
                    elif "bboxes" in ds.attrs:
                        sizes = _sizes_from_bboxes(np.asarray(ds.attrs["bboxes"], dtype=np.float32).reshape(-1, 4))
                    else:
                        raise DataError(self.path, "missing attribute 'sizes' (or SOON's 'bboxes')", record=key)
                    ids = [x.decode() if isinstance(x, bytes) else str(x) for x in ds.attrs["obj_ids"]]
                except KeyError as exc:
                    raise DataError(self.path, f"missing attribute {exc}", record=key) from None
                if not (len(feats) == len(dirs) == len(sizes) == len(ids)) or not np.isfinite(feats).all():
                    raise DataError(
                        self.path, "objects, directions, sizes and obj_ids disagree or hold NaN", record=key
                    )
                self._mem[key] = ObjectFeatures(feats, dirs, sizes, ids)
        self.dim = keep

    def get(self, scan: str, viewpoint: str) -> ObjectFeatures:
        obj = self._mem.get(feature_key(scan, viewpoint))
        if obj is None:
            return ObjectFeatures(
                np.zeros((0, self.dim), np.float32), np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), []
            )
        k = self.max_objects
        return ObjectFeatures(obj.feats[:k], obj.directions[:k], obj.sizes[:k], obj.obj_ids[:k])


@contextmanager
def _atomic_h5(path: Path, attrs: dict | None):
    """An HDF5 file written beside ``path`` and renamed into place only when the block succeeds."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with h5py.File(tmp, "w") as h5:
            for key, value in (attrs or {}).items():
                h5.attrs[key] = value
            yield h5
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_view_features(path: str | os.PathLike, features: dict[str, np.ndarray], attrs: dict | None = None) -> None:
    """Write ``{key: [36, D]}`` atomically (a temp file renamed into place)."""
    path = Path(path)
    with _atomic_h5(path, attrs) as h5:
        for key in sorted(features):
            arr = np.asarray(features[key], dtype=np.float32)
            _check_views(path, key, arr, None)
            h5.create_dataset(key, data=arr)


def write_object_features(
    path: str | os.PathLike, objects: dict[str, ObjectFeatures], attrs: dict | None = None
) -> None:
    """Write the object-feature layout ``{key: ObjectFeatures}`` atomically."""
    with _atomic_h5(Path(path), attrs) as h5:
        for key in sorted(objects):
            o = objects[key]
            ds = h5.create_dataset(key, data=np.asarray(o.feats, dtype=np.float32))
            ds.attrs["directions"] = np.asarray(o.directions, dtype=np.float32).reshape(-1, 2)
            ds.attrs["sizes"] = np.asarray(o.sizes, dtype=np.float32).reshape(-1, 2)
            ds.attrs["obj_ids"] = np.asarray([str(i) for i in o.obj_ids], dtype="S")
