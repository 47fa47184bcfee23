"""The field's released feature files read as released (DUET's HDF5 views of any name and width, DUET's merged
BBoxes.json, SOON's object files with ``bboxes``), no silent all-zero fallback, and extra training files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from qad.cli import main
from qad.data.feature_builder import FeaturePaths, build_features, default_out_dir, resolve_features
from qad.data.features import ObjectFeatureStore
from qad.data.graph import GraphStore
from qad.data.objects import BBoxIndex
from qad.errors import DataError

DUET_VIEWS = "pth_vit_base_patch16_224_imagenet.hdf5"
DUET_NOTE = "1768 wide, using its first 768 columns (DUET's layout: 768 features + 1000 logits)"


def write_duet_views(path: Path, root: Path, width: int, dtype=np.float32, seed: int = 0) -> dict:
    """DUET's layout: one dataset ``<scan>_<vp>`` of shape [36, width] per viewpoint of the root."""
    rng = np.random.default_rng(seed)
    graphs, arrays = GraphStore(root), {}
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as h5:
        for scan in graphs.scans():
            for vp in graphs[scan].viewpoints:
                arrays[f"{scan}_{vp}"] = rng.standard_normal((36, width)).astype(dtype)
                h5.create_dataset(f"{scan}_{vp}", data=arrays[f"{scan}_{vp}"])
    return arrays


@pytest.fixture
def tiny_config(tmp_path) -> Path:
    from qad.models import get_config
    from test_train import TINY_MODEL

    path = tmp_path / "tiny.json"
    path.write_text(get_config("student", **TINY_MODEL).to_json())   # states img_feat_dim 768
    return path


def _no_boxes(root: Path) -> Path:
    shutil.rmtree(root / "REVERIE" / "BBox")
    return root


def _train(root, run, config, *extra) -> int:
    return main(["train", "--data-root", str(root), "--config", str(config), "--iters", "2", "--batch-size", "2",
                 "--val-every", "0", "--no-progress", "--out", str(run), *extra])


def test_duet_file_trains_predicts_and_evaluates_from_the_cli(tiny_root, tmp_path, tiny_config, capsys):
    root = _no_boxes(tiny_root)                     # the file alone: no boxes to build zeros from
    views = root / "features" / DUET_VIEWS
    arrays = write_duet_views(views, root, 768, dtype=np.float16)
    run = tmp_path / "run"
    assert _train(root, run, tiny_config, "--view-features", str(views)) == 0
    info = json.loads((run / "run.json").read_text())
    assert info["view_features"] == str(views.resolve()) and info["object_features"] is None
    assert info["features_read"]["views"] == str(views.resolve())
    assert not (default_out_dir(root) / "views.h5").exists()          # nothing was built
    state = json.loads((run / "last" / "trainer_state.json").read_text())
    assert state["iter"] == 2

    # predict and --resume find the recorded file (the root alone would be refused: see the hint test)
    preds = tmp_path / "preds.json"
    assert main(["predict", "--run", str(run), "--split", "val_unseen", "--out", str(preds)]) == 0
    records = json.loads(preds.read_text())
    assert sorted(r["instr_id"] for r in records) == sorted(f"{p}_{k}" for p in (5, 6, 7) for k in range(3))
    assert all(r["trajectory"][0][0] in {"b0", "b1"} for r in records)
    scores = tmp_path / "scores.json"
    assert main(["evaluate", "--data-root", str(root), "--split", "val_unseen", "--preds", str(preds),
                 "--out", str(scores)]) == 0
    result = json.loads(scores.read_text())
    summary = result["summary"]
    assert summary["num_episodes"] == 9 and len(result["per_episode"]) == 9
    from qad.eval.metrics import RATE_KEYS

    rates = RATE_KEYS & summary.keys()
    assert {"sr", "osr", "spl", "ndtw", "sdtw", "cls"} <= rates          # every percentage of R2R is reported
    for key in rates:                                                     # and each is a percentage
        assert 0 <= summary[key] <= 100, (key, summary[key])
        assert all(0 <= ep[key] <= 1 for ep in result["per_episode"]), key
    assert summary["spl"] <= summary["sr"] <= summary["osr"] and summary["sdtw"] <= summary["ndtw"]
    assert 0 <= summary["ne"] < float("inf") and 0 <= summary["tl"] < float("inf")
    assert main(["train", "--out", str(run), "--resume", "--no-progress"]) == 0

    # the store holds the file's values (float16 on disk, float32 in memory)
    from qad.train.data import load_data

    data = load_data(root, "r2r", ["val_unseen"], view_features=views, img_feat_dim=768)
    got = data.features.get("scanB", "b1")
    assert got.dtype == np.float32 and np.array_equal(got, arrays["scanB_b1"].astype(np.float32))


def test_1768_wide_duet_file_is_sliced_with_a_note(tiny_root, tmp_path, tiny_config, capsys):
    views = tmp_path / DUET_VIEWS
    arrays = write_duet_views(views, tiny_root, 1768)
    capsys.readouterr()
    assert _train(tiny_root, tmp_path / "run", tiny_config, "--view-features", str(views)) == 0
    err = capsys.readouterr().err
    notes = [line for line in err.splitlines() if DUET_NOTE in line]
    assert len(notes) == 1 and str(views) in notes[0]

    from qad.train.data import load_data

    data = load_data(tiny_root, "r2r", ["val_seen"], view_features=views, img_feat_dim=768)
    assert data.features.dim == 768 and data.features.width == 1768
    assert np.array_equal(data.features.get("scanA", "a3"), arrays["scanA_a3"][:, :768])


def test_narrower_file_is_refused_in_one_line(tiny_root, tmp_path, tiny_config, capsys):
    narrow = tmp_path / "clip512.hdf5"
    write_duet_views(narrow, tiny_root, 512)
    capsys.readouterr()
    assert _train(tiny_root, tmp_path / "run", tiny_config, "--view-features", str(narrow)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert str(narrow) in err and "512" in err and "768" in err and "img_feat_dim" in err
    assert not (tmp_path / "run" / "last").exists()

    # a trained 768 model refuses it too, at predict
    run = tmp_path / "run768"
    assert _train(tiny_root, run, tiny_config) == 0
    capsys.readouterr()
    assert main(["predict", "--run", str(run), "--split", "val_unseen", "--view-features", str(narrow),
                 "--out", str(tmp_path / "p.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(narrow) in err and "512" in err and "768" in err
    assert not (tmp_path / "p.json").exists()


def test_widths_of_a_fresh_model(tiny_root, tmp_path, tiny_config):
    from qad.train.plan import ModelSource, model_config
    from qad.train.runs import feature_widths

    narrow, duet, wide = tmp_path / "n.h5", tmp_path / "d.h5", tmp_path / "w.h5"
    for path, width in ((narrow, 512), (duet, 1768), (wide, 1024)):
        write_duet_views(path, tiny_root, width)

    def widths(config, views):
        return feature_widths(ModelSource.fresh(config), model_config(config), FeaturePaths(views, None), False)

    assert widths("student-small", narrow) == (512, None, {"img_feat_dim": 512})   # a preset takes the file's
    assert widths("student-small", wide) == (1024, None, {"img_feat_dim": 1024})
    assert widths("student-small", duet) == (768, None, {})                        # DUET's logits left out
    assert widths(str(tiny_config), narrow) == (768, None, {})                     # the config says 768


def test_root_without_features_or_boxes_is_refused(tiny_root, tmp_path, tiny_config, capsys):
    root = _no_boxes(tiny_root)
    capsys.readouterr()
    assert _train(root, tmp_path / "run", tiny_config) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "--view-features" in err and "features/views.h5" in err and "REVERIE/BBox" in err and "BBoxes.json" in err
    assert not default_out_dir(root).exists()                          # no all-zero features were built
    assert main(["bench", "env", "--data-root", str(root), "--batches", "1"]) == 2
    assert "--view-features" in capsys.readouterr().err
    with pytest.raises(DataError, match="object boxes"):
        resolve_features(root)


def test_duet_named_file_in_features_gives_the_hint(tiny_root, tmp_path, tiny_config, capsys):
    root = _no_boxes(tiny_root)
    write_duet_views(root / "features" / DUET_VIEWS, root, 1768)
    capsys.readouterr()
    assert _train(root, tmp_path / "run", tiny_config) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert DUET_VIEWS in err and f"--view-features {root / 'features' / DUET_VIEWS}" in err


def _merge_bboxes(root: Path) -> dict:
    merged = {}
    for p in sorted((root / "REVERIE" / "BBox").glob("*.json")):
        scan = p.stem.rpartition("_")[0]
        for vp, objs in json.loads(p.read_text()).items():
            merged[f"{scan}_{vp}"] = objs
    return merged


def test_bboxes_json_reads_as_the_per_viewpoint_files(tiny_root, tmp_path):
    merged_root = tmp_path / "merged_root"
    shutil.copytree(tiny_root, merged_root)
    merged = _merge_bboxes(tiny_root)
    assert len(merged) == 8
    shutil.rmtree(merged_root / "REVERIE" / "BBox")
    (merged_root / "REVERIE" / "BBoxes.json").write_text(json.dumps(merged))

    per_vp, one_file = BBoxIndex(tiny_root), BBoxIndex(merged_root)
    assert one_file.scans() == per_vp.scans() == ["scanA", "scanB"]
    for scan in per_vp.scans():
        assert one_file.scan_objects(scan) == per_vp.scan_objects(scan)
    assert one_file.object_viewpoints("scanA", "7") == ["a2", "a3"]
    assert one_file.object_ids("scanB", "b1") == ["3"]

    a = build_features(tiny_root, out_dir=tmp_path / "fa", progress=False)
    b = build_features(merged_root, out_dir=tmp_path / "fb", progress=False)
    with h5py.File(a.views, "r") as fa, h5py.File(b.views, "r") as fb:
        assert sorted(fa) == sorted(fb)
        assert all(np.array_equal(fa[k][()], fb[k][()]) for k in fa)
        assert any(np.abs(fa[k][()]).sum() > 0 for k in fa)
    with h5py.File(a.objects, "r") as fa, h5py.File(b.objects, "r") as fb:
        assert sorted(fa) == sorted(fb) == ["scanA_a2", "scanA_a3", "scanB_b1", "scanB_b2"]

    # the fingerprint covers BBoxes.json: unchanged -> no-op, edited -> rebuilt
    assert not build_features(merged_root, out_dir=tmp_path / "fb", progress=False).built
    merged["scanA_a4"] = {"9": {"name": "wall#clock", "visible_pos": [2], "bbox2d": [[10, 10, 50, 50]]}}
    (merged_root / "REVERIE" / "BBoxes.json").write_text(json.dumps(merged))
    assert build_features(merged_root, out_dir=tmp_path / "fb", progress=False).built

    # both forms: the per-viewpoint file wins for its viewpoint, BBoxes.json adds the others
    (tiny_root / "REVERIE" / "BBoxes.json").write_text(json.dumps(
        {"scanA_a2": {"99": {"name": "lamp", "visible_pos": [1], "bbox2d": [[0, 0, 5, 5]]}},
         "scanA_a5": {"98": {"name": "rug", "visible_pos": [3], "bbox2d": [[0, 0, 9, 9]]}}}))
    both = BBoxIndex(tiny_root)
    assert both.object_ids("scanA", "a2") == ["7"] and both.object_ids("scanA", "a5") == ["98"]


def test_soon_bboxes_attribute_gives_soons_box_feature(tmp_path, capsys):
    from qad.agent.map import _object_tokens

    path = tmp_path / "filtered_butd_bboxes.hdf5"
    feats = np.random.default_rng(1).standard_normal((2, 2048)).astype(np.float32)
    bboxes = np.array([[100, 50, 400, 350], [0, 0, 600, 120]], dtype=np.float32)   # x1, y1, x2, y2 in 600x600
    with h5py.File(path, "w") as h5:
        ds = h5.create_dataset("scanA_a2", data=feats)
        ds.attrs["directions"] = np.array([[0.5, 0.1], [3.0, -0.2]], dtype=np.float32)
        ds.attrs["bboxes"] = bboxes
        ds.attrs["obj_ids"] = np.array([b"11", b"12"])
        bad = h5.create_dataset("scanA_a3", data=feats)
        bad.attrs["directions"] = np.zeros((2, 2), np.float32)
        bad.attrs["obj_ids"] = np.array([b"1", b"2"])
    with pytest.raises(DataError, match=r"'sizes' \(or SOON's 'bboxes'\)") as err:
        ObjectFeatureStore(path, max_objects=100)
    assert err.value.record == "scanA_a3"
    with h5py.File(path, "a") as h5:
        del h5["scanA_a3"]

    store = ObjectFeatureStore(path, max_objects=100)
    objs = store.get("scanA", "a2")
    assert store.dim == 2048 and objs.obj_ids == ["11", "12"]
    np.testing.assert_allclose(objs.sizes, [[320, 240], [640, 96]])               # (w, h) at 640x480
    _, loc, ids = _object_tokens(SimpleNamespace(objects=objs, heading=0.0, elevation=0.0), 2048)
    h, w = (bboxes[:, 3] - bboxes[:, 1]) / 600, (bboxes[:, 2] - bboxes[:, 0]) / 600
    np.testing.assert_allclose(loc[:, -3:], np.stack([h, w, h * w], axis=1), rtol=1e-6)   # SOON's normalisation
    assert ids == ["11", "12"]

    # object files follow the width rule too
    capsys.readouterr()
    assert ObjectFeatureStore(path, dim=1024).get("scanA", "a2").feats.shape == (2, 1024)
    assert "2048 wide, using its first 1024 columns" in capsys.readouterr().err
    with pytest.raises(DataError, match="2048 wide, narrower than the model's obj_feat_dim 4096"):
        ObjectFeatureStore(path, dim=4096)


def test_train_splits_add_the_episodes_of_named_splits_and_files(tiny_root, tmp_path, tiny_config):
    from qad.train.config import TrainConfig
    from qad.train.data import load_data
    from qad.train.trainer import Trainer
    from test_train import tiny_model

    aug = {"distance": 3.0, "scan": "scanA", "path_id": 100, "path": ["a2", "a3"], "heading": 0.3,
           "instructions": ["go to a3", "walk to a3"]}
    (tiny_root / "R2R" / "R2R_prevalent_aug.json").write_text(json.dumps([aug]))
    extra = tmp_path / "aug" / "my_paths.json"
    extra.parent.mkdir()
    extra.write_text(json.dumps([{**aug, "path_id": 200, "path": ["a4", "a3", "a2"], "distance": 6.0}]))

    run = tmp_path / "run"
    assert _train(tiny_root, run, tiny_config, "--train-splits", "train", "prevalent_aug", str(extra)) == 0
    cfg = TrainConfig.load(run / "train_config.json")
    assert cfg.train_splits == ("train", "prevalent_aug", str(extra.resolve()))

    data = load_data(tiny_root, "r2r", [*cfg.train_splits, "val_unseen"])
    assert [e.instr_id for e in data.splits["prevalent_aug"]] == ["100_0", "100_1"]
    assert [e.path for e in data.splits[str(extra.resolve())]] == [["a4", "a3", "a2"]] * 2
    trainer = Trainer(tiny_model(), cfg, data, tmp_path / "t", progress=False)
    ids = [e.instr_id for e in trainer.train_eps]
    assert len(ids) == 9 + 2 + 2 and {"100_0", "200_1", "1_0"} <= set(ids)

    # an older saved config's train_split still loads
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"train_split": "prevalent_aug", "iters": 3}))
    assert TrainConfig.load(old).train_splits == ("prevalent_aug",)
