"""REVERIE-format object boxes per viewpoint, from either release form:

- ``REVERIE/BBox/<scan>_<viewpoint>.json`` (REVERIE's release), one file per viewpoint:
  ``{viewpoint: {objId: {"name", "visible_pos": [view 0-35], "bbox2d": [[x, y, w, h]]}}}``;
- ``REVERIE/BBoxes.json`` (DUET's merged release), one file for every viewpoint:
  ``{"<scan>_<viewpoint>": {objId: {"name", "visible_pos", "bbox2d", ...}}}``.

Boxes are in 640x480 images of the 36 views; names join words with ``#``. Where both exist, a
viewpoint's per-viewpoint file is used and ``BBoxes.json`` adds only the viewpoints that have no file
of their own.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from ..errors import DataError
from .geometry import NUM_VIEWS

IMAGE_W, IMAGE_H = 640, 480
MERGED_FILE = "BBoxes.json"


@dataclass(frozen=True)
class ObjectBox:
    """One object around a viewpoint: its boxes ``[(view, x, y, w, h)]`` in the views that see it."""

    obj_id: str
    name: str
    boxes: tuple[tuple[int, float, float, float, float], ...]

    @property
    def words(self) -> str:
        return self.name.replace("#", " ").strip()


def _read_object_json(path: Path) -> dict:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(path, f"cannot read BBox JSON: {exc}") from None
    except RecursionError:
        raise DataError(path, "BBox JSON nested too deeply to read") from None
    if not isinstance(data, dict):
        raise DataError(path, "expected an object keyed by viewpoint")
    return data


def parse_objects(path: Path, vp: str, objs, record: str | None = None) -> list[ObjectBox]:
    """The objects of one viewpoint, ``{objId: {"name", "visible_pos", "bbox2d"}}``; ``record`` names it in errors."""
    record = record or vp
    if not isinstance(objs, dict):
        raise DataError(path, "objects must be an object keyed by objId", record=record)
    boxes = []
    for obj_id, rec in objs.items():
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
            raise DataError(path, f"malformed object: {exc}", record=f"{record}/{obj_id}") from None
    return boxes


def parse_bbox_file(path: Path, expect_viewpoint: str | None = None) -> dict[str, list[ObjectBox]]:
    """One per-viewpoint file ``REVERIE/BBox/<scan>_<vp>.json``: ``{viewpoint: [ObjectBox]}``."""
    out = {}
    for vp, objs in _read_object_json(path).items():
        if expect_viewpoint is not None and vp != expect_viewpoint:
            raise DataError(path, f"names viewpoint {vp}, expected {expect_viewpoint}", record=vp)
        out[vp] = parse_objects(path, vp, objs)
    return out


def split_key(key: str) -> tuple[str, str]:
    """``"<scan>_<viewpoint>"`` -> (scan, viewpoint); viewpoint ids hold no ``_``."""
    scan, _, vp = key.rpartition("_")
    return scan, vp


class BBoxIndex:
    """Object boxes of a data root (``REVERIE/BBox/`` files and/or ``REVERIE/BBoxes.json``), read per scan
    on demand; where both name a viewpoint, its per-viewpoint file wins."""

    def __init__(self, data_root: str | os.PathLike, strict: bool = True):
        self.dir = Path(data_root) / "REVERIE" / "BBox"
        self.merged_file = Path(data_root) / "REVERIE" / MERGED_FILE
        self.strict = strict
        self.skipped = 0
        self._scans: dict[str, dict[str, list[ObjectBox]]] = {}
        self._files: dict[str, list[Path]] | None = None
        self._merged: dict[str, dict[str, object]] | None = None  # scan -> vp -> raw objects

    def _index_files(self) -> dict[str, list[Path]]:
        """Per-viewpoint files by scan."""
        if self._files is None:
            files: dict[str, list[Path]] = {}
            if self.dir.is_dir():
                for p in sorted(self.dir.glob("*.json")):
                    files.setdefault(split_key(p.stem)[0], []).append(p)
            self._files = files
        return self._files

    def _merged_records(self) -> dict[str, dict[str, object]]:
        """``BBoxes.json`` grouped by scan (raw records, parsed per scan on demand); empty if absent."""
        if self._merged is None:
            grouped: dict[str, dict[str, object]] = {}
            if self.merged_file.is_file():
                for key, objs in _read_object_json(self.merged_file).items():
                    scan, vp = split_key(str(key))
                    if not scan:
                        if self.strict:
                            raise DataError(self.merged_file, "key is not <scan>_<viewpoint>", record=str(key))
                        self.skipped += 1
                        continue
                    grouped.setdefault(scan, {})[vp] = objs
            self._merged = grouped
        return self._merged

    def has_boxes(self) -> bool:
        """Whether the root has any box file (per-viewpoint files or ``BBoxes.json``)."""
        return bool(self._index_files()) or self.merged_file.is_file()

    def source_files(self, scan: str | None = None) -> list[Path]:
        """The files holding a scan's boxes (every box file of the root when ``scan`` is None)."""
        files = self._index_files()
        out = [p for s in (sorted(files) if scan is None else [scan]) for p in files.get(s, [])]
        if self.merged_file.is_file() and (scan is None or scan in self._merged_records()):
            out.append(self.merged_file)
        return out

    def source(self, scan: str, viewpoint: str) -> Path:
        """The file a viewpoint's boxes come from (for error messages)."""
        own = self.dir / f"{scan}_{viewpoint}.json"
        return own if own in self._index_files().get(scan, []) or not self.merged_file.is_file() else self.merged_file

    def scans(self) -> list[str]:
        return sorted(set(self._index_files()) | set(self._merged_records()))

    def scan_objects(self, scan: str) -> dict[str, list[ObjectBox]]:
        """``{viewpoint: [ObjectBox]}`` for one scan (empty when it has no boxes)."""
        cached = self._scans.get(scan)
        if cached is None:
            cached = {}
            for vp, objs in self._merged_records().get(scan, {}).items():
                try:
                    cached[vp] = parse_objects(self.merged_file, vp, objs, record=f"{scan}_{vp}")
                except DataError:
                    if self.strict:
                        raise
                    self.skipped += 1
            for p in self._index_files().get(scan, []):
                vp = split_key(p.stem)[1]
                try:
                    cached.update(parse_bbox_file(p, expect_viewpoint=vp))
                except DataError:
                    if self.strict:
                        raise
                    self.skipped += 1
                    cached.pop(vp, None)  # a bad per-viewpoint file is skipped, not replaced by BBoxes.json
            self._scans[scan] = cached
        return cached

    def object_ids(self, scan: str, viewpoint: str) -> list[str]:
        """Ids of the objects boxed around one viewpoint (empty when it has no boxes)."""
        return [o.obj_id for o in self.scan_objects(scan).get(viewpoint, [])]

    def object_viewpoints(self, scan: str, obj_id: str) -> list[str]:
        """Viewpoints from which object ``obj_id`` is boxed in at least one view."""
        return sorted(
            vp for vp, objs in self.scan_objects(scan).items() if any(o.obj_id == str(obj_id) and o.boxes for o in objs)
        )
