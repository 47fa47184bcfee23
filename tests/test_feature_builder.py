"""The object-observation feature builder and `qad features build` (QAD_CACHE: conftest's tmp dir)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from qad.cli import main
from qad.data.feature_builder import (
    FOCAL_PX,
    box_direction,
    build_features,
    ensure_features,
    feature_paths,
    name_embeddings,
    orthogonal_projection,
)
from qad.data.features import FeatureStore, ObjectFeatureStore
from qad.data.geometry import view_angles
from qad.errors import ConfigError, DataError

E = 384  # MiniLM-L6 width: part 1 is columns [:E], part 2 [E:]


def _write_scan(root: Path, scan: str, positions: dict[str, tuple], visible: set[tuple[str, str]]) -> None:
    names = list(positions)
    records = []
    for a in names:
        x, y, z = positions[a]
        pose = [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]
        seen = [(a, b) in visible or (b, a) in visible for b in names]
        records.append({"image_id": a, "pose": pose, "included": True, "visible": seen,
                        "unobstructed": seen, "height": 1.5})
    (root / "connectivity").mkdir(parents=True, exist_ok=True)
    (root / "connectivity" / f"{scan}_connectivity.json").write_text(json.dumps(records))


def _write_bbox(root: Path, scan: str, vp: str, objects: dict[str, tuple[str, list]]) -> Path:
    """objects: {obj_id: (name, [(view, x, y, w, h), ...])}."""
    body = {vp: {oid: {"name": name, "visible_pos": [b[0] for b in boxes], "bbox2d": [list(b[1:]) for b in boxes]}
                 for oid, (name, boxes) in objects.items()}}
    path = root / "REVERIE" / "BBox" / f"{scan}_{vp}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(body))
    return path


@pytest.fixture
def root(tmp_path) -> Path:
    """scanA: a0 sees a1 3 m along +y (view 12) and a3 12 m along -y; a2 (along +x) is not in sight.
    scanB: two viewpoints, one with a chair."""
    root = tmp_path / "root"
    _write_scan(root, "scanA", {"a0": (0, 0, 1.5), "a1": (0, 3, 1.5), "a2": (3, 0, 1.5), "a3": (0, -12, 1.5)},
                {("a0", "a1"), ("a0", "a3"), ("a1", "a2")})
    _write_bbox(root, "scanA", "a0", {"1": ("bath#tub", [(14, 100, 80, 400, 300)]),
                                      "2": ("towel", [(14, 10, 10, 40, 30), (15, 10, 10, 40, 30)]),
                                      "3": ("bed", [(20, 0, 0, 640, 480)]),
                                      "4": ("lamp", [])})
    _write_bbox(root, "scanA", "a1", {"7": ("refrigerator", [(0, 200, 100, 100, 200)])})
    _write_bbox(root, "scanA", "a2", {"8": ("piano", [(5, 0, 0, 300, 300)])})
    _write_bbox(root, "scanA", "a3", {"9": ("sofa", [(3, 0, 0, 300, 300)])})
    _write_scan(root, "scanB", {"b0": (0, 0, 0), "b1": (1, 1, 0)}, {("b0", "b1")})
    _write_bbox(root, "scanB", "b0", {"1": ("chair", [(12, 0, 0, 320, 240), (13, 320, 0, 320, 240)])})
    return root


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    return float(_unit(a) @ _unit(b))


def test_outputs_read_back_in_the_standard_layouts(root, tmp_path):
    paths = build_features(root, out_dir=tmp_path / "out", progress=False)
    views = FeatureStore(paths.views)
    assert views.keys == {"scanA_a0", "scanA_a1", "scanA_a2", "scanA_a3", "scanB_b0", "scanB_b1"}
    assert views.dim == 2 * E and views.get("scanA", "a0").shape == (36, 2 * E)
    objects = ObjectFeatureStore(paths.objects)
    a0 = objects.get("scanA", "a0")
    assert a0.obj_ids == ["3", "1", "2"]  # largest box first; the lamp has no box and is left out
    assert a0.feats.shape == (3, E)
    np.testing.assert_allclose(a0.sizes, [[640, 480], [400, 300], [40, 30]])
    np.testing.assert_allclose(a0.directions[0], np.array(view_angles(20)), atol=1e-6)  # centred box
    assert objects.get("scanB", "b1").feats.shape == (0, E)


def test_builds_the_shared_tiny_root(tiny_root):
    paths = build_features(tiny_root, progress=False)
    assert FeatureStore(paths.views).keys == {"scanA_a0", "scanA_a1", "scanA_a2", "scanA_a3", "scanA_a4",
                                              "scanB_b0", "scanB_b1", "scanB_b2"}  # a5 is not included
    objects = ObjectFeatureStore(paths.objects)
    assert objects.get("scanA", "a2").obj_ids == ["7"] and objects.get("scanA", "a0").obj_ids == []


def test_box_direction_follows_the_60_degree_vertical_field_of_view():
    half_h = math.atan(320 / FOCAL_PX)  # half the horizontal field of view, about 37.6 degrees
    assert math.degrees(half_h) == pytest.approx(37.59, abs=0.01)
    heading, elevation = box_direction(np.array([12, 12, 24]), np.array([640, 320, 320]),
                                       np.array([240, 0, 0]), np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(heading, [half_h, 0, 0], atol=1e-9)
    np.testing.assert_allclose(np.degrees(elevation), [0, 30, 60], atol=1e-9)
    heading, _ = box_direction(np.array([12]), np.array([0]), np.array([240]), np.zeros(1), np.zeros(1))
    assert heading[0] == pytest.approx(2 * math.pi - half_h)


def test_part1_shows_the_objects_boxed_in_the_view(root, tmp_path):
    feats = FeatureStore(build_features(root, out_dir=tmp_path / "out", progress=False).views).get("scanA", "a0")
    tub, towel, bed = name_embeddings(["bath tub", "towel", "bed"])
    view14, view20 = feats[14, :E], feats[20, :E]  # view 20 looks the opposite way from view 14
    assert _cos(view14, tub) > max(_cos(view14, towel), _cos(view14, bed), _cos(view20, tub))
    assert _cos(view20, bed) > 0.999
    assert _cos(feats[15, :E], towel) > 0.999
    assert np.linalg.norm(feats[15, :E]) == pytest.approx(math.sqrt(40 * 30 / (640 * 480)), rel=1e-5)
    boxed = {14, 15, 20}
    assert not feats[[v for v in range(36) if v not in boxed], :E].any()


def test_part2_carries_the_objects_of_neighbours_in_sight(root, tmp_path):
    feats = FeatureStore(build_features(root, out_dir=tmp_path / "out", progress=False).views).get("scanA", "a0")
    (fridge,) = name_embeddings(["refrigerator"])
    assert _cos(feats[12, E:], fridge) > 0.999
    assert np.linalg.norm(feats[12, E:]) == pytest.approx(math.exp(-1.0), rel=1e-5)  # 3 m away, 3 m decay
    # a2 (view 15) is not in line of sight and a3 (view 18) is beyond 10 m: nothing else in part 2
    assert not np.delete(feats[:, E:], 12, axis=0).any()


def test_deterministic_and_a_rerun_is_a_noop(root, tmp_path):
    first = build_features(root, out_dir=tmp_path / "one", progress=False)
    second = build_features(root, out_dir=tmp_path / "two", progress=False)
    assert first.built and second.built
    for name in ("views", "objects"):
        with h5py.File(getattr(first, name)) as h1, h5py.File(getattr(second, name)) as h2:
            assert sorted(h1) == sorted(h2)
            for key in h1:
                assert np.array_equal(h1[key][()], h2[key][()])
    stamp = first.views.stat().st_mtime_ns
    again = build_features(root, out_dir=tmp_path / "one", progress=False)
    assert not again.built and first.views.stat().st_mtime_ns == stamp
    _write_bbox(root, "scanB", "b1", {"5": ("desk", [(3, 0, 0, 100, 100)])})
    changed = build_features(root, out_dir=tmp_path / "one", progress=False)
    assert changed.built and ObjectFeatureStore(changed.objects).get("scanB", "b1").obj_ids == ["5"]
    assert build_features(root, out_dir=tmp_path / "one", progress=False, force=True).built


def test_dim_uses_a_fixed_orthogonal_projection(root, tmp_path):
    narrow_q, wide_q = orthogonal_projection(2 * E, 32), orthogonal_projection(20, 50)
    np.testing.assert_allclose(narrow_q.T @ narrow_q, np.eye(32), atol=1e-9)
    np.testing.assert_allclose(wide_q @ wide_q.T, np.eye(20), atol=1e-9)  # widening keeps inner products
    assert np.array_equal(orthogonal_projection(20, 50), wide_q)
    base = FeatureStore(build_features(root, out_dir=tmp_path / "base", progress=False).views)
    narrow = FeatureStore(build_features(root, out_dir=tmp_path / "narrow", dim=32, progress=False).views)
    assert narrow.dim == 32
    np.testing.assert_allclose(narrow.get("scanA", "a0"), base.get("scanA", "a0") @ narrow_q, atol=1e-5)
    with pytest.raises(ConfigError):
        build_features(root, out_dir=tmp_path / "bad", dim=0, progress=False)


def _bad_inputs(root: Path) -> dict[str, Path]:
    bbox = root / "REVERIE" / "BBox"
    malformed = bbox / "scanA_a2.json"
    return {
        "malformed": malformed,
        "unknown_viewpoint": bbox / "scanA_zz.json",
        "view_out_of_range": bbox / "scanB_b1.json",
        "scan_without_connectivity": bbox / "scanC_c0.json",
    }


def _make_bad(root: Path, kind: str) -> Path:
    path = _bad_inputs(root)[kind]
    if kind == "malformed":
        path.write_text('{"a2": {"8": {"name": "piano"')
    elif kind == "unknown_viewpoint":
        _write_bbox(root, "scanA", "zz", {"1": ("chair", [(0, 0, 0, 10, 10)])})
    elif kind == "view_out_of_range":
        _write_bbox(root, "scanB", "b1", {"1": ("chair", [(36, 0, 0, 10, 10)])})
    else:
        _write_bbox(root, "scanC", "c0", {"1": ("chair", [(0, 0, 0, 10, 10)])})
    return path


@pytest.mark.parametrize("kind", ["malformed", "unknown_viewpoint", "view_out_of_range", "scan_without_connectivity"])
def test_bad_input_names_the_file_and_leaves_no_output(root, tmp_path, kind):
    bad = _make_bad(root, kind)
    out = tmp_path / "out"
    with pytest.raises(DataError) as err:
        build_features(root, out_dir=out, progress=False)
    assert bad.name in str(err.value)
    assert not out.exists() or not any(out.iterdir())
    lenient = build_features(root, out_dir=out, strict=False, progress=False)
    assert lenient.skipped == 1 and FeatureStore(lenient.views).keys >= {"scanA_a0", "scanB_b0"}


def test_ensure_features_builds_once_and_prefers_user_files(root):
    first = ensure_features(root, progress=False)
    assert first.built and (first.views, first.objects) == (feature_paths(root).views, feature_paths(root).objects)
    assert not ensure_features(root, progress=False).built
    user = root / "features" / "views.h5"
    user.parent.mkdir()
    user.write_bytes(first.views.read_bytes())
    paths = feature_paths(root)
    assert paths.views == user and paths.objects == first.objects


def test_cli_build(root, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["features", "build", "--data-root", str(root), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "built in" in text and str(out / "views.h5") in text
    assert main(["features", "build", "--data-root", str(root), "--out", str(out)]) == 0
    assert "up to date" in capsys.readouterr().out
    _make_bad(root, "malformed")
    assert main(["features", "build", "--data-root", str(root), "--out", str(out), "--force"]) == 2
    assert "scanA_a2.json" in capsys.readouterr().err


def test_two_real_scans(shared_data, tmp_path):
    scan, vp = "17DRP5sb8fy", "00ebbf3782c64d74aaf7dd39cd561175"
    paths = build_features(shared_data, out_dir=tmp_path / "real", scans=[scan, "1LXtFkjw3qL"], progress=False)
    views = FeatureStore(paths.views)
    assert {k.split("_")[0] for k in views.keys} == {scan, "1LXtFkjw3qL"}
    feats = views.get(scan, vp)
    names = ["mirror", "bottle", "sink", "toilet", "light"]  # objects of this viewpoint
    table = dict(zip(names, name_embeddings(names)))
    # object 67 (mirror) fills view 15 (a 362x413 box) next to a small bottle; view 21 faces away
    scores = {n: _cos(feats[15, :E], e) for n, e in table.items()}
    assert max(scores, key=scores.get) == "mirror" and scores["mirror"] > 0.95
    assert not feats[21, :E].any() and not feats[9].any()  # nothing boxed, no neighbour that way
    assert "67" in ObjectFeatureStore(paths.objects).get(scan, vp).obj_ids
