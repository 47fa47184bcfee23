"""Per-viewpoint feature stores in the standard HDF5 layouts.

View features: key ``<scan>_<viewpoint>`` holds float ``[36, D]`` (views ordered ``12*e + h``).
Object features: key ``<scan>_<viewpoint>`` holds float ``[n_obj, D]`` with attributes
``directions`` ``[n, 2]`` (absolute heading, elevation of the box centre), ``sizes`` ``[n, 2]``
(w, h in pixels of a 640x480 view) and ``obj_ids`` ``[n]``; a missing key means no objects.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..errors import DataError
from .geometry import NUM_VIEWS


def feature_key(scan: str, viewpoint: str) -> str:
    return f"{scan}_{viewpoint}"


def _check_views(path, key: str, arr: np.ndarray, dim: int | None) -> np.ndarray:
    if arr.ndim != 2 or arr.shape[0] != NUM_VIEWS or (dim is not None and arr.shape[1] < dim):
        want = f"[36, {dim}]" if dim else "[36, D]"
        raise DataError(path, f"feature has shape {list(arr.shape)}, expected {want}", record=key)
    if not np.isfinite(arr).all():
        raise DataError(path, "feature contains NaN or inf", record=key)
    return arr


class FeatureStore:
    """Read view features ``[36, D]`` from an HDF5 file, all in memory (default) or lazily.

    ``dim`` keeps the first ``dim`` columns (e.g. 768 of DUET's 768 + 1000 logits).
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
        first = self._h5[keys[0]]
        self.dim = int(dim or first.shape[-1])
        self.keys = set(keys)
        self._mem: dict[str, np.ndarray] | None = None
        if in_memory:
            self._mem = {k: _check_views(self.path, k, self._h5[k][()][:, : self.dim].astype(np.float32), self.dim)
                         for k in keys}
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
        return _check_views(self.path, key, self._h5[key][()][:, : self.dim].astype(np.float32), self.dim)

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


class ObjectFeatureStore:
    """Read the REVERIE object-feature layout (held in memory)."""

    def __init__(self, path: str | os.PathLike, max_objects: int = 20):
        self.path = Path(path)
        if not self.path.exists():
            raise DataError(self.path, "object feature file not found (build it with `qad features build`)")
        self.max_objects = max_objects
        self._mem: dict[str, ObjectFeatures] = {}
        with h5py.File(self.path, "r") as h5:
            for key in h5.keys():
                ds = h5[key]
                feats = ds[()].astype(np.float32)
                try:
                    dirs = np.asarray(ds.attrs["directions"], dtype=np.float32).reshape(-1, 2)
                    sizes = np.asarray(ds.attrs["sizes"], dtype=np.float32).reshape(-1, 2)
                    ids = [x.decode() if isinstance(x, bytes) else str(x) for x in ds.attrs["obj_ids"]]
                except KeyError as exc:
                    raise DataError(self.path, f"missing attribute {exc}", record=key) from None
                if not (len(feats) == len(dirs) == len(sizes) == len(ids)) or not np.isfinite(feats).all():
                    raise DataError(self.path, "objects, directions, sizes and obj_ids disagree or hold NaN",
                                    record=key)
                self._mem[key] = ObjectFeatures(feats, dirs, sizes, ids)
        self.dim = next((o.feats.shape[1] for o in self._mem.values() if len(o.feats)), 0)

    def get(self, scan: str, viewpoint: str) -> ObjectFeatures:
        obj = self._mem.get(feature_key(scan, viewpoint))
        if obj is None:
            return ObjectFeatures(np.zeros((0, self.dim), np.float32), np.zeros((0, 2), np.float32),
                                  np.zeros((0, 2), np.float32), [])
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


def write_object_features(path: str | os.PathLike, objects: dict[str, ObjectFeatures], attrs: dict | None = None) -> None:
    """Write the object-feature layout ``{key: ObjectFeatures}`` atomically."""
    with _atomic_h5(Path(path), attrs) as h5:
        for key in sorted(objects):
            o = objects[key]
            ds = h5.create_dataset(key, data=np.asarray(o.feats, dtype=np.float32))
            ds.attrs["directions"] = np.asarray(o.directions, dtype=np.float32).reshape(-1, 2)
            ds.attrs["sizes"] = np.asarray(o.sizes, dtype=np.float32).reshape(-1, 2)
            ds.attrs["obj_ids"] = np.asarray([str(i) for i in o.obj_ids], dtype="S")
