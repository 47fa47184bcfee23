"""REVERIE-format per-viewpoint object boxes: ``REVERIE/BBox/<scan>_<viewpoint>.json``.

Each file is ``{viewpoint: {objId: {"name", "visible_pos": [view 0-35], "bbox2d": [[x, y, w, h]]}}}``
in 640x480 images of the 36 views; names join words with ``#``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from ..errors import DataError
from .geometry import NUM_VIEWS

IMAGE_W, IMAGE_H = 640, 480


@dataclass(frozen=True)
class ObjectBox:
    """One object around a viewpoint: its boxes ``[(view, x, y, w, h)]`` in the views that see it."""

    obj_id: str
    name: str
    boxes: tuple[tuple[int, float, float, float, float], ...]

    @property
    def words(self) -> str:
        return self.name.replace("#", " ").strip()


def parse_bbox_file(path: Path, expect_viewpoint: str | None = None) -> dict[str, list[ObjectBox]]:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(path, f"cannot read BBox JSON: {exc}") from None
    if not isinstance(data, dict):
        raise DataError(path, "expected an object keyed by viewpoint")
    out = {}
    for vp, objs in data.items():
        if expect_viewpoint is not None and vp != expect_viewpoint:
            raise DataError(path, f"names viewpoint {vp}, expected {expect_viewpoint}", record=vp)
        if not isinstance(objs, dict):
            raise DataError(path, "objects must be an object keyed by objId", record=vp)
        boxes = []
        for obj_id, rec in objs.items():
            name = f"{vp}/{obj_id}"
            try:
                views, bb = rec["visible_pos"], rec["bbox2d"]
                if len(views) != len(bb):
                    raise ValueError("visible_pos and bbox2d differ in length")
                items = []
                for v, box in zip(views, bb):
                    v = int(v)
                    if not 0 <= v < NUM_VIEWS:
                        raise ValueError(f"view {v} out of 0-35")
                    x, y, w, h = (float(t) for t in box)
                    items.append((v, x, y, w, h))
                boxes.append(ObjectBox(str(obj_id), str(rec["name"]), tuple(items)))
            except (KeyError, TypeError, ValueError) as exc:
                raise DataError(path, f"malformed object: {exc}", record=name) from None
        out[vp] = boxes
    return out


class BBoxIndex:
    """Object boxes of a data root, read per scan on demand."""

    def __init__(self, data_root: str | os.PathLike, strict: bool = True):
        self.dir = Path(data_root) / "REVERIE" / "BBox"
        self.strict = strict
        self.skipped = 0
        self._scans: dict[str, dict[str, list[ObjectBox]]] = {}
        self._files: dict[str, list[Path]] | None = None

    def _index_files(self) -> dict[str, list[Path]]:
        if self._files is None:
            files: dict[str, list[Path]] = {}
            if self.dir.is_dir():
                for p in sorted(self.dir.glob("*.json")):
                    scan, _, _vp = p.stem.rpartition("_")
                    files.setdefault(scan, []).append(p)
            self._files = files
        return self._files

    def scans(self) -> list[str]:
        return sorted(self._index_files())

    def scan_objects(self, scan: str) -> dict[str, list[ObjectBox]]:
        """``{viewpoint: [ObjectBox]}`` for one scan (empty when it has no BBox files)."""
        cached = self._scans.get(scan)
        if cached is None:
            cached = {}
            for p in self._index_files().get(scan, []):
                try:
                    cached.update(parse_bbox_file(p, expect_viewpoint=p.stem.rpartition("_")[2]))
                except DataError:
                    if self.strict:
                        raise
                    self.skipped += 1
            self._scans[scan] = cached
        return cached

    def object_ids(self, scan: str, viewpoint: str) -> list[str]:
        """Ids of the objects boxed around one viewpoint (empty when it has no BBox file)."""
        return [o.obj_id for o in self.scan_objects(scan).get(viewpoint, [])]

    def object_viewpoints(self, scan: str, obj_id: str) -> list[str]:
        """Viewpoints from which object ``obj_id`` is boxed in at least one view."""
        return sorted(vp for vp, objs in self.scan_objects(scan).items()
                      if any(o.obj_id == str(obj_id) and o.boxes for o in objs))
