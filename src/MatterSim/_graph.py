"""The simulator's view of the connectivity files: every record in file order (excluded ones too, as ``ix`` counts
them), 32-bit positions, and the per-node geometry of each navigable neighbour that does not depend on the camera."""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import math
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from qad.errors import DataError


class InvalidScanError(IndexError, ValueError):
    """An unknown scan id (the real simulator raises IndexError ``map::at``)."""


@dataclass
class Neighbours:
    """Navigable neighbours of one node, in index order, with the camera-independent parts of the simulator's
    arithmetic (all float32, as its glm::vec3 positions are): ``xy`` the horizontal offset, ``normed`` its unit
    vector, ``distance`` the 3-D length, ``elevation`` the absolute elevation (double, atan2 of the float32 parts)."""

    index: np.ndarray
    xy: np.ndarray
    normed: np.ndarray
    distance: np.ndarray
    elevation: np.ndarray


@dataclass
class Scan:
    scan: str
    viewpoints: list[str]
    included: np.ndarray
    positions: np.ndarray  # [N, 3] float32
    unobstructed: np.ndarray  # [N, N] bool, row = from
    index: dict[str, int] = field(init=False)
    _neighbours: dict[int, Neighbours] = field(init=False, default_factory=dict, repr=False)

    def __post_init__(self):
        self.index = {}
        for i, vp in enumerate(self.viewpoints):
            self.index.setdefault(vp, i)

    def neighbours(self, ix: int) -> Neighbours:
        cached = self._neighbours.get(ix)
        if cached is None:
            row = self.unobstructed[ix] & self.included
            row[ix] = False
            idx = np.flatnonzero(row)
            delta = self.positions[idx] - self.positions[ix]  # float32, as glm's vec3 subtraction
            sq = delta * delta
            distance = np.sqrt((sq[:, 0] + sq[:, 1]) + sq[:, 2])
            xy = delta[:, :2]
            hlen = np.sqrt(sq[:, 0] + sq[:, 1])
            with np.errstate(divide="ignore", invalid="ignore"):
                inv = np.float32(1.0) / hlen  # glm::normalize: v * (1 / sqrt(dot(v, v)))
            normed = xy * inv[:, None]
            elevation = np.array([math.atan2(z, h) for z, h in zip(delta[:, 2].tolist(), hlen.tolist())])
            cached = Neighbours(idx, xy, normed, distance, elevation)
            self._neighbours[ix] = cached
        return cached


_ATAN2F: list[Callable[[np.ndarray, np.ndarray], np.ndarray]] = []


def atan2f(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The C library's single-precision ``atan2f``, which the simulator's ``atan2`` of two floats calls: numpy's
    float32 arctan2 where it gives the same bits (it calls atan2f unless it has a SIMD version of its own, as on
    AVX-512, one unit of the last place apart on some inputs), else atan2f itself through ctypes."""
    if not _ATAN2F:
        _ATAN2F.append(_pick_atan2f())
    return _ATAN2F[0](y, x)


def libm_atan2f() -> Callable[[np.ndarray, np.ndarray], np.ndarray] | None:
    """The C library's atan2f over float32 arrays, through ctypes (None without a C math library)."""
    try:
        libm = ctypes.CDLL(ctypes.util.find_library("m") or "libm.so.6")
        c_atan2f = libm.atan2f
    except (OSError, AttributeError):
        return None
    c_atan2f.argtypes = [ctypes.c_float, ctypes.c_float]
    c_atan2f.restype = ctypes.c_float

    def with_libm(y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return np.array([c_atan2f(a, b) for a, b in zip(y.tolist(), x.tolist())], dtype=np.float32)

    return with_libm


def _pick_atan2f() -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    with_libm = libm_atan2f()
    if with_libm is None:
        return np.arctan2  # no C library to ask (the real simulator does not build there either)
    rng = np.random.default_rng(0)
    y, x = (rng.standard_normal((2, 4096)) * 4).astype(np.float32)
    return np.arctan2 if np.array_equal(np.arctan2(y, x), with_libm(y, x)) else with_libm


def _read_scan(path: Path, scan: str) -> Scan:
    try:
        records = json.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(
            f"MatterSim: Could not open navigation graph file: {path}, is path valid? (scan {scan} is listed in "
            "scans.txt)"
        ) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(path, f"cannot read connectivity JSON: {exc}") from None
    if not isinstance(records, list) or not records:
        raise DataError(path, "expected a non-empty list of viewpoint records")
    n = len(records)
    viewpoints, included, positions = [], np.zeros(n, dtype=bool), np.zeros((n, 3), dtype=np.float32)
    unobstructed = np.zeros((n, n), dtype=bool)
    for k, rec in enumerate(records):
        name = rec.get("image_id", f"#{k}") if isinstance(rec, dict) else f"#{k}"
        try:
            pose, flags = rec["pose"], rec["unobstructed"]
            if len(pose) != 16 or len(flags) != n:
                raise ValueError(f"pose must have 16 numbers and unobstructed {n} flags")
            viewpoints.append(str(rec["image_id"]))
            included[k] = bool(rec["included"])
            positions[k] = (float(pose[3]), float(pose[7]), float(pose[11]))
            unobstructed[k] = np.asarray(flags, dtype=bool)
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise DataError(path, f"malformed viewpoint record: {exc}", record=str(name)) from None
    return Scan(scan, viewpoints, included, positions, unobstructed)


class NavGraph:
    """The scans listed in ``<navGraphPath>/scans.txt``, each read on first use."""

    def __init__(self, path: str):
        self.path = path
        listing = Path(path) / "scans.txt"
        try:
            self.scan_ids = listing.read_text().split()
        except OSError:
            raise ValueError(f"MatterSim: Could not open list of scans at: {listing}, is path valid?") from None
        self._known = set(self.scan_ids)
        self._scans: dict[str, Scan] = {}
        self._lock = threading.Lock()

    def scan(self, scan_id: str) -> Scan:
        found = self._scans.get(scan_id)
        if found is not None:
            return found
        if scan_id not in self._known:
            raise InvalidScanError(
                f"MatterSim: unknown scanId {scan_id!r}: not listed in {Path(self.path) / 'scans.txt'}"
            )
        with self._lock:
            found = self._scans.get(scan_id)
            if found is None:
                found = _read_scan(Path(self.path) / f"{scan_id}_connectivity.json", scan_id)
                self._scans[scan_id] = found
        return found


_GRAPHS: dict[str, NavGraph] = {}
_GRAPHS_LOCK = threading.Lock()


def nav_graph(path: str) -> NavGraph:
    """One NavGraph per folder, shared by every Simulator of the process (the real one keeps a single instance)."""
    key = os.path.realpath(path)
    with _GRAPHS_LOCK:
        graph = _GRAPHS.get(key)
        if graph is None:
            graph = _GRAPHS[key] = NavGraph(path)
    return graph
