"""Navigation graphs of Matterport3D scans, read from the simulator's connectivity JSON."""

from __future__ import annotations

import hashlib
import io
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from ..errors import DataError
from ..paths import atomic_write_bytes, read_json, root_cache
from .geometry import heading_elevation, view_index

GRAPH_CACHE_VERSION = 1


@dataclass(frozen=True)
class Candidate:
    """A navigable neighbour seen from a viewpoint (absolute angles, metres)."""

    viewpoint: str
    heading: float
    elevation: float
    distance: float
    view_index: int


@dataclass
class ScanGraph:
    """One scan's graph over its ``included`` viewpoints.

    ``positions`` is ``[N, 3]`` (x, y, z in metres), ``dist`` and ``pred`` are the all-pairs
    shortest distances ``[N, N]`` (inf when unreachable) and predecessors (-1 for none),
    ``visible`` the line-of-sight matrix ``[N, N]``.
    """

    scan: str
    viewpoints: list[str]
    positions: np.ndarray
    adjacency: list[list[int]]
    dist: np.ndarray
    pred: np.ndarray
    visible: np.ndarray
    index: dict[str, int] = field(init=False)
    _candidates: dict[int, list[Candidate]] = field(init=False, default_factory=dict, repr=False)

    def __post_init__(self):
        self.index = {vp: i for i, vp in enumerate(self.viewpoints)}

    def __contains__(self, viewpoint: str) -> bool:
        return viewpoint in self.index

    def __len__(self) -> int:
        return len(self.viewpoints)

    def idx(self, viewpoint: str) -> int:
        try:
            return self.index[viewpoint]
        except KeyError:
            raise KeyError(f"viewpoint {viewpoint} is not in scan {self.scan}") from None

    def distance(self, a: str, b: str) -> float:
        """Shortest-path distance in metres between two viewpoints (inf if unreachable)."""
        return float(self.dist[self.idx(a), self.idx(b)])

    def path(self, a: str, b: str) -> list[str]:
        """Shortest path from ``a`` to ``b``, both included; ValueError if unreachable."""
        return [self.viewpoints[i] for i in self.path_idx(self.idx(a), self.idx(b))]

    def path_idx(self, a: int, b: int) -> list[int]:
        if a == b:
            return [a]
        if not np.isfinite(self.dist[a, b]):
            raise ValueError(f"{self.viewpoints[b]} is unreachable from {self.viewpoints[a]} in {self.scan}")
        out = [b]
        while out[-1] != a:
            out.append(int(self.pred[a, out[-1]]))
        return out[::-1]

    def next_hop(self, a: int, b: int) -> int:
        """The first node after ``a`` on the shortest path to ``b`` (``a`` itself if equal)."""
        if a == b:
            return a
        node = b
        while True:
            prev = int(self.pred[a, node])
            if prev == a:
                return node
            if prev < 0:
                raise ValueError(f"{self.viewpoints[b]} is unreachable from {self.viewpoints[a]} in {self.scan}")
            node = prev

    @property
    def hops(self) -> np.ndarray:
        """Hop counts of the shortest paths ``[N, N]`` (-1 when unreachable), computed on first use."""
        cached = self.__dict__.get("_hops")
        if cached is None:
            n = len(self.viewpoints)
            rows = [i for i, nbrs in enumerate(self.adjacency) for _ in nbrs]
            cols = [j for nbrs in self.adjacency for j in nbrs]
            mat = csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
            h = shortest_path(mat, method="D", directed=False, unweighted=True)
            cached = self.__dict__["_hops"] = np.where(np.isfinite(h), h, -1).astype(np.int32)
        return cached

    def ndtw(self, trajectory: list[int], reference: list[int], threshold: float = 3.0) -> float:
        """Normalised dynamic time warping ``exp(-DTW / (threshold |R|))`` between two node-index lists, taken raw
        (repeats kept), with shortest distances as the cost (Ilharco et al. 2019, ``dtw.py``)."""
        cost = self.dist[np.ix_(reference, trajectory)]  # [R, P]
        acc = np.full((len(reference) + 1, len(trajectory) + 1), np.inf)
        acc[0, 0] = 0.0
        for i in range(1, len(reference) + 1):
            for j in range(1, len(trajectory) + 1):
                acc[i, j] = cost[i - 1, j - 1] + min(acc[i - 1, j], acc[i, j - 1], acc[i - 1, j - 1])
        return math.exp(-float(acc[-1, -1]) / (threshold * len(reference)))

    def neighbors(self, viewpoint: str) -> list[str]:
        return [self.viewpoints[j] for j in self.adjacency[self.idx(viewpoint)]]

    def is_edge(self, a: str, b: str) -> bool:
        return self.idx(b) in self.adjacency[self.idx(a)]

    def candidates_idx(self, i: int) -> list[Candidate]:
        """Every navigable neighbour of node ``i`` with its absolute angles and view index."""
        cached = self._candidates.get(i)
        if cached is None:
            nbrs = self.adjacency[i]
            delta = self.positions[nbrs] - self.positions[i] if nbrs else np.zeros((0, 3))
            heading, elevation = heading_elevation(delta)
            views = view_index(heading, elevation) if nbrs else np.zeros(0, dtype=np.int64)
            cached = [
                Candidate(
                    self.viewpoints[j],
                    float(heading[k]),
                    float(elevation[k]),
                    float(np.linalg.norm(delta[k])),
                    int(np.atleast_1d(views)[k]),
                )
                for k, j in enumerate(nbrs)
            ]
            self._candidates[i] = cached
        return cached

    def candidates(self, viewpoint: str) -> list[Candidate]:
        return self.candidates_idx(self.idx(viewpoint))


def _is_flag(value) -> bool:
    """A connectivity flag: JSON true/false (0 and 1 read alike); a string such as "false" is not one."""
    return isinstance(value, bool) or (type(value) is int and value in (0, 1))


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_record(rec, n_all: int, seen: dict[str, int]) -> None:
    """KeyError, TypeError or ValueError naming what is wrong with one viewpoint record of a file of ``n_all``:
    its pose, id, flags, or an id ``seen`` already (id: record index)."""
    pose = rec["pose"]
    if not isinstance(pose, list) or len(pose) != 16 or not all(_is_number(x) for x in pose):
        raise ValueError("pose must be a list of 16 finite numbers")
    if not isinstance(rec["image_id"], str) or not rec["image_id"]:
        raise ValueError(f"image_id must be a non-empty string, not {rec['image_id']!r}")
    if not rec["image_id"].isprintable():  # "b0\x00" or "b2\u200b" (a zero-width space) printed as b0, b2
        raise ValueError(f"image_id holds a control character or an invisible one: {ascii(rec['image_id'])}")
    for key in ("unobstructed", "visible"):
        flags = rec[key]
        if not isinstance(flags, list) or len(flags) != n_all:
            raise ValueError(f"{key} must be a list of one flag per viewpoint ({n_all})")
        bad = next((f for f in flags if not _is_flag(f)), None)
        if bad is not None:
            raise ValueError(f"{key} holds {bad!r}: flags must be true/false")
    if not _is_flag(rec["included"]):
        raise ValueError(f"included must be true/false, not {rec['included']!r}")
    if rec["image_id"] in seen:
        raise ValueError(f"viewpoint id {rec['image_id']!r} is used again (first by record #{seen[rec['image_id']]})")


def _links(records: list, keep: list[int]) -> tuple[list[tuple[int, int]], np.ndarray]:
    """The edges (unobstructed pairs) and the visibility matrix among the ``keep`` records, in their indices."""
    keep_set = {k: i for i, k in enumerate(keep)}
    edges = []
    visible = np.zeros((len(keep), len(keep)), dtype=bool)
    for k in keep:
        i = keep_set[k]
        rec = records[k]
        for j_all, flag in enumerate(rec["unobstructed"]):
            if flag and j_all in keep_set and j_all != k:
                edges.append((i, keep_set[j_all]))
        for j_all, flag in enumerate(rec["visible"]):
            if flag and j_all in keep_set:
                visible[i, keep_set[j_all]] = True
    return edges, visible


def parse_connectivity(path: str | os.PathLike, scan: str | None = None):
    """Read a connectivity JSON into (viewpoints, positions, edges, visible) over included nodes."""
    path = Path(path)
    scan = scan or path.name.replace("_connectivity.json", "")
    records = read_json(path)
    if not isinstance(records, list) or not records:
        raise DataError(path, "expected a non-empty list of viewpoint records")
    n_all = len(records)
    keep, viewpoints, positions = [], [], []
    seen: dict[str, int] = {}
    for k, rec in enumerate(records):
        if not isinstance(rec, dict):
            raise DataError(path, f"a viewpoint record must be an object, got {type(rec).__name__}", record=f"#{k}")
        name = rec.get("image_id", f"#{k}")
        try:
            _check_record(rec, n_all, seen)
        except (KeyError, TypeError, ValueError) as exc:
            why = f"no field {exc.args[0]!r}" if isinstance(exc, KeyError) else str(exc)
            raise DataError(
                path,
                f"malformed viewpoint record: {why}",
                record=name if isinstance(name, str) and name.isprintable() else f"#{k}",
            ) from None
        seen[rec["image_id"]] = k
        if rec["included"]:
            pose = rec["pose"]
            keep.append(k)
            viewpoints.append(rec["image_id"])
            positions.append([float(pose[3]), float(pose[7]), float(pose[11])])
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    edges, visible = _links(records, keep)
    links = set(edges)
    one_way = next(((i, j) for i, j in edges if (j, i) not in links), None)
    if one_way is not None:  # the release's links go both ways; one edited on one side joined the two anyway
        i, j = one_way
        raise DataError(
            path,
            f"malformed viewpoint record: unobstructed links it to {viewpoints[j]}, whose record does not link back "
            "(a connectivity file's links go both ways)",
            record=viewpoints[i],
        )
    for i, j in edges:  # poses of 1e300: each finite, their distance not (before: "goal is unreachable")
        with np.errstate(over="ignore", invalid="ignore"):
            length = float(np.linalg.norm(pos[i] - pos[j]))
        if not math.isfinite(length):
            raise DataError(
                path,
                f"the edge {viewpoints[i]} - {viewpoints[j]} has no finite length (poses beyond any distance)",
                record=viewpoints[i],
            )
    return scan, viewpoints, pos, edges, visible


def _adjacency(n: int, edges) -> list[list[int]]:
    adj: list[set[int]] = [set() for _ in range(n)]
    for i, j in edges:
        adj[i].add(j)
        adj[j].add(i)
    return [sorted(s) for s in adj]


def _all_pairs(n: int, positions: np.ndarray, adjacency: list[list[int]]):
    rows, cols, weights = [], [], []
    for i, nbrs in enumerate(adjacency):
        for j in nbrs:
            rows.append(i)
            cols.append(j)
            weights.append(max(float(np.linalg.norm(positions[i] - positions[j])), 1e-9))
    mat = csr_matrix((weights, (rows, cols)), shape=(n, n))
    dist, pred = shortest_path(mat, method="D", directed=False, return_predecessors=True)
    return dist.astype(np.float64), pred.astype(np.int32)


def load_graph(conn_file: str | os.PathLike, cache: str | os.PathLike | None = None) -> ScanGraph:
    """Load a scan graph; all-pairs paths are cached in ``cache`` (a folder) keyed by file content."""
    conn_file = Path(conn_file)
    scan, viewpoints, positions, edges, visible = parse_connectivity(conn_file)
    adjacency = _adjacency(len(viewpoints), edges)
    dist = pred = None
    cache_file = None
    if cache is not None:
        digest = hashlib.sha1(conn_file.read_bytes()).hexdigest()[:16]
        cache_file = Path(cache) / f"{scan}-{digest}-v{GRAPH_CACHE_VERSION}.npz"
        if cache_file.exists():
            try:
                with np.load(cache_file, allow_pickle=False) as z:
                    dist, pred = z["dist"], z["pred"]
            except (OSError, ValueError, KeyError):
                dist = pred = None
    if dist is None or dist.shape != (len(viewpoints),) * 2:
        dist, pred = _all_pairs(len(viewpoints), positions, adjacency)
        if cache_file is not None:
            buf = io.BytesIO()
            np.savez(buf, dist=dist, pred=pred)
            atomic_write_bytes(cache_file, buf.getvalue())
    assert pred is not None  # computed or loaded with dist
    return ScanGraph(scan, viewpoints, positions, adjacency, dist, pred, visible)


class GraphStore:
    """The graphs of one data root, loaded on demand and kept in memory."""

    def __init__(self, data_root: str | os.PathLike, cache: str | os.PathLike | None = "auto"):
        self.root = Path(data_root)
        self.conn_dir = self.root / "connectivity"
        if not self.conn_dir.is_dir():
            raise DataError(self.conn_dir, "no connectivity/ folder in this data root")
        self.cache = root_cache(self.root) / "graphs" if cache == "auto" else cache
        self._graphs: dict[str, ScanGraph] = {}

    def scans(self) -> list[str]:
        return sorted(p.name[: -len("_connectivity.json")] for p in self.conn_dir.glob("*_connectivity.json"))

    def has_scan(self, scan: str) -> bool:
        return scan in self._graphs or (self.conn_dir / f"{scan}_connectivity.json").exists()

    def __getitem__(self, scan: str) -> ScanGraph:
        graph = self._graphs.get(scan)
        if graph is None:
            conn = self.conn_dir / f"{scan}_connectivity.json"
            if not conn.exists():
                raise DataError(conn, f"scan {scan} has no connectivity file")
            graph = self._graphs[scan] = load_graph(conn, self.cache)
        return graph

    def load_all(self) -> dict[str, ScanGraph]:
        for scan in self.scans():
            self[scan]
        return dict(self._graphs)
