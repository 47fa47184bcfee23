"""Object-observation features: what each of the 36 views of a viewpoint shows, from REVERIE boxes.

No images are available, so a view's feature is built from the names of the objects boxed in it
(part 1) and the objects around the viewpoints seen in its direction (part 2); see docs/features.md.
The output uses the standard layouts of :mod:`qad.data.features`, so real CLIP features placed in
``<root>/features/`` replace it without any other change.

View feature ``[36, D]``, default ``D = 2E`` (E = encoder width, 384 for MiniLM-L6):

- part 1 of view v: ``sum_o w_ov e_o / max(1, sum_o w_ov)`` over the boxes in view v, with
  ``w = sqrt(box area / image area)`` and ``e_o`` the unit-length name embedding;
- part 2 of view v: ``sum_j a_j p_j / max(1, sum_j a_j)`` over the viewpoints j in line of sight within
  :data:`SIGHT_RADIUS_M` whose direction falls in view v and that have objects, with
  ``a_j = exp(-d_j / DISTANCE_DECAY_M)`` and ``p_j`` the mean name embedding of j's boxed objects.

Both parts have norm at most 1; an empty view is zero. ``dim`` maps the ``2E`` columns through a
fixed seeded random orthogonal projection.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import h5py
import numpy as np
from scipy.sparse import csr_matrix
from tqdm import tqdm

from ..errors import ConfigError, DataError
from ..paths import atomic_write_bytes, cache_dir, root_cache
from .features import ObjectFeatures, feature_key, write_object_features, write_view_features
from .geometry import NUM_VIEWS, TWO_PI, heading_elevation, view_angles, view_index
from .graph import GraphStore, ScanGraph
from .objects import IMAGE_H, IMAGE_W, MERGED_FILE, BBoxIndex, ObjectBox
from .text import resolve_encoder_dir

BUILDER_VERSION = 1
SIGHT_RADIUS_M = 10.0
DISTANCE_DECAY_M = 3.0
CAMERA_VFOV = math.radians(60.0)  # the simulator's R2R/REVERIE camera: 640x480, 60 degrees vertical
FOCAL_PX = (IMAGE_H / 2) / math.tan(CAMERA_VFOV / 2)
PROJECTION_SEED = 0
VIEWS_FILE, OBJECTS_FILE = "views.h5", "objects.h5"


@dataclass(frozen=True)
class FeaturePaths:
    """The view and object feature files of a data root (``objects`` None: none at all); ``skipped`` bad
    records, ``built`` if just written."""

    views: Path
    objects: Path | None
    skipped: int = 0
    built: bool = False


def default_out_dir(data_root: str | os.PathLike) -> Path:
    """Where the builder writes a root's features: ``root_cache(root)/features``."""
    return root_cache(data_root) / "features"


def feature_paths(data_root: str | os.PathLike) -> FeaturePaths:
    """``<root>/features/views.h5`` / ``objects.h5`` where present (user-supplied), else the builder's."""
    user, built = Path(data_root) / "features", default_out_dir(data_root)
    pick = [user / name if (user / name).exists() else built / name for name in (VIEWS_FILE, OBJECTS_FILE)]
    return FeaturePaths(pick[0], pick[1])


def box_direction(view, x, y, w, h) -> tuple[np.ndarray, np.ndarray]:
    """Absolute heading in [0, 2pi) and elevation of box centres in 640x480 views (pinhole camera)."""
    view_heading, view_elev = view_angles(np.asarray(view))
    right = np.asarray(x, dtype=np.float64) + np.asarray(w) / 2 - IMAGE_W / 2
    up = IMAGE_H / 2 - (np.asarray(y, dtype=np.float64) + np.asarray(h) / 2)
    forward_w = FOCAL_PX * np.cos(view_elev) - up * np.sin(view_elev)
    up_w = FOCAL_PX * np.sin(view_elev) + up * np.cos(view_elev)
    heading = np.mod(view_heading + np.arctan2(right, forward_w), TWO_PI)
    return heading, np.arctan2(up_w, np.hypot(right, forward_w))


def orthogonal_projection(d_in: int, d_out: int, seed: int = PROJECTION_SEED) -> np.ndarray:
    """A fixed random ``[d_in, d_out]`` matrix with orthonormal columns (d_out <= d_in) or rows."""
    big, small = max(d_in, d_out), min(d_in, d_out)
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((big, small)))
    q = q * np.where(np.diag(r) < 0, -1.0, 1.0)
    return q if d_out <= d_in else q.T


def _encoder_id(encoder) -> str:
    """The encoder folder and its files' names and sizes (changes when the model does)."""
    path = resolve_encoder_dir(encoder)
    files = sorted((p.name, p.stat().st_size) for p in path.iterdir() if p.is_file())
    return json.dumps([str(path.resolve()), files])


@lru_cache(maxsize=2)
def _phrase_embedder(encoder_dir: str):
    """One loaded encoder per folder and process."""
    from .text import PhraseEmbedder

    return PhraseEmbedder(encoder_dir)


def name_embeddings(names: list[str], encoder=None) -> np.ndarray:
    """Unit-length embeddings ``[len(names), E]`` of object names, cached on disk per encoder + name set."""
    distinct = sorted(set(names))
    key = hashlib.sha1("\n".join([_encoder_id(encoder), *distinct]).encode()).hexdigest()[:20]
    path = cache_dir() / "name-embeddings" / f"{key}.npz"
    table = None
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as z:
                if list(z["names"]) == distinct:
                    table = z["embeddings"]
        except (OSError, ValueError, KeyError):
            table = None
    if table is None:
        raw = _phrase_embedder(str(resolve_encoder_dir(encoder)))(distinct).astype(np.float64)
        table = (raw / np.maximum(np.linalg.norm(raw, axis=1, keepdims=True), 1e-12)).astype(np.float32)
        buf = io.BytesIO()
        np.savez(buf, names=np.asarray(distinct, dtype=str), embeddings=table)
        atomic_write_bytes(path, buf.getvalue())
    row = {n: i for i, n in enumerate(distinct)}
    return table[[row[n] for n in names]].reshape(len(names), -1)


def _bbox_files(index: BBoxIndex, scan: str) -> list[Path]:
    """A scan's box files: its per-viewpoint files, and ``BBoxes.json`` where that names the scan."""
    return index.source_files(scan)


def _fingerprint(root: Path, graphs: GraphStore, index: BBoxIndex, scans: list[str], options: dict) -> str:
    """sha1 over the bytes of the input files (connectivity, BBox files, BBoxes.json) and the options."""
    digest = hashlib.sha1(json.dumps(options, sort_keys=True).encode())
    files = [graphs.conn_dir / f"{s}_connectivity.json" for s in scans]
    bbox_scans = index.scans() if options["scans"] is None else scans
    files += [p for s in bbox_scans for p in index._index_files().get(s, [])]
    if index.merged_file.is_file():
        files.append(index.merged_file)  # once, whichever scans it names
    for p in files:
        data = p.read_bytes() if p.exists() else b""
        digest.update(f"{p.relative_to(root)}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


def _recorded(path: Path | None) -> dict:
    """The builder attributes of an output file (empty if missing or unreadable)."""
    try:
        with h5py.File(path, "r") as h5:
            return {k: h5.attrs[k] for k in ("fingerprint", "options", "skipped") if k in h5.attrs}
    except (OSError, ValueError):
        return {}


def _read_scans(
    graphs: GraphStore, index: BBoxIndex, scans: list[str], check_orphans: bool, strict: bool, progress: bool
) -> tuple[dict[str, ScanGraph], dict[str, dict[str, list[ObjectBox]]], int]:
    """Graphs and validated objects of the scans, and the number of bad records skipped."""
    skipped = 0
    if check_orphans:
        known = set(graphs.scans())
        for scan in index.scans():
            if scan not in known:
                files = _bbox_files(index, scan)
                if strict:
                    raise DataError(files[0], f"BBox file for scan {scan}, which has no connectivity file", record=scan)
                skipped += len(files)
    loaded: dict = {}
    objects: dict = {}
    for scan in tqdm(scans, desc="reading scans", unit="scan", disable=not progress):
        graph = loaded[scan] = graphs[scan]
        objects[scan] = {}
        for vp, objs in index.scan_objects(scan).items():
            if vp not in graph:
                if strict:
                    raise DataError(
                        index.source(scan, vp), f"names viewpoint {vp}, which scan {scan} does not include", record=vp
                    )
                skipped += 1
                continue
            objects[scan][vp] = [o for o in objs if o.boxes]
    return loaded, objects, skipped + index.skipped


def _weighted_mean(weights: csr_matrix, values: np.ndarray) -> np.ndarray:
    """``weights @ values`` with each row divided by ``max(1, row weight sum)``."""
    total = np.asarray(weights.sum(axis=1)).reshape(-1, 1)
    return (weights @ values) / np.maximum(total, 1.0)


def scan_view_features(
    graph: ScanGraph, objects: dict[str, list[ObjectBox]], name_row: dict[str, int], table: np.ndarray
) -> np.ndarray:
    """Parts 1 and 2 of every view of every viewpoint: ``[N, 36, 2E]`` (float64), table ``[names, E]``."""
    n, n_names = len(graph), len(table)
    view_rows, view_cols, view_w, pool_rows, pool_cols = [], [], [], [], []
    for vp, objs in objects.items():
        i = graph.index[vp]
        for obj in objs:
            k = name_row[obj.words]
            pool_rows.append(i)
            pool_cols.append(k)
            for view, _x, _y, w, h in obj.boxes:
                view_rows.append(i * NUM_VIEWS + view)
                view_cols.append(k)
                view_w.append(math.sqrt(min(max(w * h, 0.0) / (IMAGE_W * IMAGE_H), 1.0)))
    shown = csr_matrix((view_w, (view_rows, view_cols)), shape=(n * NUM_VIEWS, n_names))
    part1 = _weighted_mean(shown, table)
    around = csr_matrix((np.ones(len(pool_rows)), (pool_rows, pool_cols)), shape=(n, n_names))
    counts = np.asarray(around.sum(axis=1)).reshape(-1)
    pooled = (around @ table) / np.maximum(counts, 1.0)[:, None]

    sight = graph.visible & (counts > 0)[None, :]
    np.fill_diagonal(sight, False)
    src, dst = np.nonzero(sight)
    delta = graph.positions[dst] - graph.positions[src]
    dist = np.linalg.norm(delta, axis=1)
    near = dist <= SIGHT_RADIUS_M
    src, dst, delta, dist = src[near], dst[near], delta[near], dist[near]
    views = np.asarray(view_index(*heading_elevation(delta)), dtype=np.int64).reshape(-1)
    toward = csr_matrix((np.exp(-dist / DISTANCE_DECAY_M), (src * NUM_VIEWS + views, dst)), shape=(n * NUM_VIEWS, n))
    part2 = _weighted_mean(toward, pooled)
    return np.concatenate([part1, part2], axis=1).reshape(n, NUM_VIEWS, -1)


def scan_object_features(
    scan: str, objects: dict[str, list[ObjectBox]], name_row: dict[str, int], table: np.ndarray
) -> dict[str, ObjectFeatures]:
    """REVERIE layout per viewpoint: rows ordered by largest box area (then obj_id), unit name embeddings."""
    out = {}
    for vp, objs in objects.items():
        if not objs:
            continue
        largest = [max(o.boxes, key=lambda b: b[3] * b[4]) for o in objs]
        order = sorted(range(len(objs)), key=lambda k: (-largest[k][3] * largest[k][4], objs[k].obj_id))
        boxes = np.asarray([largest[k] for k in order], dtype=np.float64)
        heading, elevation = box_direction(boxes[:, 0].astype(np.int64), *boxes[:, 1:].T)
        out[feature_key(scan, vp)] = ObjectFeatures(
            feats=table[[name_row[objs[k].words] for k in order]],
            directions=np.stack([heading, elevation], axis=1),
            sizes=boxes[:, 3:5],
            obj_ids=[objs[k].obj_id for k in order],
        )
    return out


def load_encoder_width(encoder=None) -> int:
    """Hidden size of a text encoder folder, read from its config.json."""
    path = resolve_encoder_dir(encoder) / "config.json"
    try:
        return int(json.loads(path.read_text())["hidden_size"])
    except (OSError, ValueError, KeyError) as exc:
        raise ConfigError(f"{path}: cannot read hidden_size ({exc})") from None


def build_features(
    data_root: str | os.PathLike,
    out_dir: str | os.PathLike | None = None,
    encoder=None,
    dim: int | None = None,
    force: bool = False,
    progress: bool = True,
    strict: bool = True,
    scans: list[str] | None = None,
) -> FeaturePaths:
    """Write ``views.h5`` (``[36, D]`` per viewpoint) and ``objects.h5`` for a data root; a no-op when the
    inputs and options are unchanged. ``scans`` limits the build to some scans (default all);
    ``strict=False`` skips bad BBox records (counted in ``skipped``) instead of raising DataError."""
    root = Path(data_root)
    if dim is not None and int(dim) <= 0:
        raise ConfigError(f"feature dim must be positive, got {dim}")
    out = Path(out_dir) if out_dir is not None else default_out_dir(root)
    views_file, objects_file = out / VIEWS_FILE, out / OBJECTS_FILE
    paths = FeaturePaths(views_file, objects_file)
    for path in (views_file, objects_file) if out_dir is not None else ():
        if os.path.lexists(path) and "fingerprint" not in _recorded(path):  # a file of the user's, never replaced
            raise ConfigError(
                f"{path}: exists and was not written by qad features build (features of your own?); it is left "
                "as it is: choose another output folder"
            )
    graphs, index = GraphStore(root), BBoxIndex(root, strict=strict)
    selected = graphs.scans() if scans is None else sorted(set(scans))
    for scan in selected:
        if not graphs.has_scan(scan):
            raise DataError(graphs.conn_dir / f"{scan}_connectivity.json", f"scan {scan} has no connectivity file")
    width = 2 * load_encoder_width(encoder)
    dim = None if dim is None or int(dim) == width else int(dim)
    options = {
        "version": BUILDER_VERSION,
        "encoder_id": _encoder_id(encoder),
        "dim": dim,
        "strict": strict,
        "scans": None if scans is None else selected,
    }
    fingerprint = _fingerprint(root, graphs, index, selected, options)
    options["encoder"] = None if encoder is None else str(encoder)
    recorded = [_recorded(p) for p in (paths.views, paths.objects)]
    if not force and all(r.get("fingerprint") == fingerprint for r in recorded):
        return FeaturePaths(paths.views, paths.objects, int(recorded[0].get("skipped", 0)))

    loaded, objects, skipped = _read_scans(graphs, index, selected, scans is None, strict, progress)
    names = sorted({o.words for per_scan in objects.values() for objs in per_scan.values() for o in objs})
    table = name_embeddings(names, encoder).astype(np.float64) if names else np.zeros((0, width // 2))
    name_row = {n: i for i, n in enumerate(names)}
    table32 = table.astype(np.float32)
    projection = None if dim is None else orthogonal_projection(width, dim)
    views, objs_out = {}, {}
    for scan in tqdm(selected, desc="building features", unit="scan", disable=not progress):
        feats = scan_view_features(loaded[scan], objects[scan], name_row, table)
        if projection is not None:
            feats = feats @ projection
        feats = feats.astype(np.float32)
        for i, vp in enumerate(loaded[scan].viewpoints):
            views[feature_key(scan, vp)] = feats[i]
        objs_out.update(scan_object_features(scan, objects[scan], name_row, table32))
    attrs = {
        "fingerprint": fingerprint,
        "options": json.dumps(options, sort_keys=True),
        "skipped": skipped,
        "layout": "object-observation features from REVERIE boxes (not image features); docs/features.md",
    }
    write_view_features(paths.views, views, attrs)
    write_object_features(objects_file, objs_out, attrs)
    return FeaturePaths(paths.views, paths.objects, skipped, built=True)


def _no_features_message(root: Path) -> str:
    """Why a root has no view features, and what to provide (one line)."""
    user = root / "features"
    others = (
        sorted(
            p.name
            for p in user.glob("*")
            if p.suffix.lower() in (".h5", ".hdf5", ".hdf") and p.name not in (VIEWS_FILE, OBJECTS_FILE)
        )
        if user.is_dir()
        else []
    )
    if others:
        names = ", ".join(others)
        return (
            f"no features/{VIEWS_FILE}, but features/ holds {names}: pass --view-features "
            f"{user / others[0]} (and --object-features for object features)"
        )
    return (
        f"no view features and no object boxes: provide a feature file (--view-features FILE, or "
        f"features/{VIEWS_FILE} in the root) or object boxes (REVERIE/BBox/<scan>_<viewpoint>.json or "
        f"REVERIE/{MERGED_FILE}) to build them from"
    )


def resolve_features(
    data_root: str | os.PathLike,
    views: str | os.PathLike | None = None,
    objects: str | os.PathLike | None = None,
    progress: bool = True,
) -> FeaturePaths:
    """The feature files a command reads: ``views``/``objects`` where given (any name), else the root's
    ``features/views.h5`` / ``objects.h5``, else the builder's (built from the root's boxes if missing or
    stale). ``objects`` is None when there are no object features at all (no file and no boxes). A root
    with neither a view-feature file nor boxes raises DataError saying which to provide (never all-zero
    features)."""
    root = Path(data_root)
    given = [None if p is None else Path(p) for p in (views, objects)]
    for p in given:
        if p is not None and not p.is_file():
            raise DataError(p, "feature file not found" if not p.exists() else "is not a file")
    user = [
        given[k] or (root / "features" / name if (root / "features" / name).is_file() else None)
        for k, name in enumerate((VIEWS_FILE, OBJECTS_FILE))
    ]
    if user[0] is not None and user[1] is not None:  # all(user): paths are never falsy
        return FeaturePaths(user[0], user[1])
    if not BBoxIndex(root).has_boxes():
        if user[0] is None:
            raise DataError(root, _no_features_message(root))
        return FeaturePaths(user[0], None)
    out = default_out_dir(root)
    try:
        last = json.loads(_recorded(out / VIEWS_FILE).get("options", "{}"))
    except (TypeError, ValueError):
        last = {}
    built = build_features(
        root, encoder=last.get("encoder"), dim=last.get("dim"), strict=bool(last.get("strict", True)), progress=progress
    )
    return FeaturePaths(user[0] or built.views, user[1] or built.objects, built.skipped, built.built)


def ensure_features(data_root: str | os.PathLike, progress: bool = True) -> FeaturePaths:
    """The feature files of a root: user-supplied ones (``features/``) as they are, the builder's rebuilt if
    missing or stale (keeping the encoder, dim and strictness of the last build into the default folder).
    ``resolve_features`` with no files given."""
    return resolve_features(data_root, progress=progress)
