"""``qad features extract`` (qad.data.extract): skybox images -> rendered 36 views -> a local image model ->
a DUET-layout HDF5 file; resumable, refusing bad input in one line. Tiny randomly initialised models."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from PIL import Image

from qad.cli import main
from qad.data.extract import ExtractConfig, ImageModel, Preprocess, extract_features, read_preprocess
from qad.data.features import FeatureStore
from qad.data.graph import GraphStore
from qad.data.render import Camera, load_skybox, pose_rotation, render_36

KEYS = ["scanA_a0", "scanA_a1", "scanA_a2", "scanA_a3", "scanA_a4", "scanB_b0", "scanB_b1", "scanB_b2"]
SMALL = ["--width", "32", "--height", "24", "--face-size", "16", "--no-progress"]


def vit(folder: Path, hidden: int = 32, labels: int | None = 10, image: int = 32, preprocessor: bool = True) -> Path:
    from transformers import ViTConfig, ViTForImageClassification, ViTModel
    from transformers.utils import logging as hf_logging

    torch.manual_seed(0)
    cfg = ViTConfig(image_size=image, patch_size=16, hidden_size=hidden, num_hidden_layers=1, num_attention_heads=4,
                    intermediate_size=64, num_labels=labels or 2)
    model = ViTForImageClassification(cfg) if labels else ViTModel(cfg, add_pooling_layer=False)
    hf_logging.disable_progress_bar()  # no "Writing model shards" bar in the captured stderr
    try:
        model.save_pretrained(folder)
    finally:
        hf_logging.enable_progress_bar()
    if preprocessor:
        (folder / "preprocessor_config.json").write_text(json.dumps({
            "do_resize": True, "size": {"height": image, "width": image}, "resample": 2, "do_rescale": True,
            "rescale_factor": 1 / 255, "do_normalize": True, "image_mean": [0.5, 0.4, 0.3],
            "image_std": [0.2, 0.25, 0.3]}))
    return folder


def skyboxes(root: Path, size: int = 16, strip: bool = False) -> Path:
    rng = np.random.default_rng(0)
    for key in KEYS:
        scan, vp = key.split("_")
        folder = root / scan / "matterport_skybox_images"
        folder.mkdir(parents=True, exist_ok=True)
        faces = rng.integers(0, 255, (6, size, size, 3), dtype=np.uint8)
        if strip:
            Image.fromarray(np.concatenate(list(faces), axis=1)).save(folder / f"{vp}_skybox_small.jpg", "JPEG")
        else:
            for i in range(6):
                Image.fromarray(faces[i]).save(folder / f"{vp}_skybox{i}_sami.jpg", "JPEG", quality=95)
    return root


def extract_args(root, sky, model, out, *extra):
    return ["features", "extract", "--data-root", str(root), "--skyboxes", str(sky), "--model", str(model),
            "--out", str(out), *SMALL, *extra]


@pytest.fixture
def sky(tmp_path):
    return skyboxes(tmp_path / "sky")


def test_file_has_duet_layout_and_the_model_s_values(tiny_root, sky, tmp_path, capsys):
    model_dir = vit(tmp_path / "vit")
    out = tmp_path / "views.hdf5"
    assert main(extract_args(tiny_root, sky, model_dir, out, "--logits", "--batch-size", "7")) == 0
    printed = capsys.readouterr().out
    assert "images/s" in printed and "[36, 42]" in printed and "preprocessor_config.json" in printed
    with h5py.File(out, "r") as h5:
        assert sorted(h5.keys()) == KEYS
        arr = h5["scanA_a2"][()]
    assert arr.shape == (36, 42) and arr.dtype == np.float32
    assert not out.with_name(out.name + ".partial").exists()
    # the same numbers by hand: render the views, run the model; logits = the head of the features
    model = ImageModel(model_dir)
    faces = load_skybox(sky, "scanA", "a2", face_size=16)
    conn = json.loads((tiny_root / "connectivity" / "scanA_connectivity.json").read_text())
    pose = next(r["pose"] for r in conn if r["image_id"] == "a2")
    views = render_36(faces, Camera(32, 24), pose_rotation(pose), as_uint8=False).round()
    want = model(views, logits=True).numpy()
    assert np.allclose(arr, want, atol=1e-4)
    with torch.no_grad():
        head = model.model.classifier(torch.from_numpy(arr[:, :32])).numpy()
    assert np.allclose(arr[:, 32:], head, atol=1e-4)
    assert not np.allclose(arr[0], arr[12])  # views differ


def test_file_trains_through_view_features(tiny_root, sky, tmp_path, capsys):
    from qad.models import get_config
    from test_train import TINY_MODEL

    model_dir = vit(tmp_path / "vit768", hidden=768, labels=None)
    out = tmp_path / "views768.hdf5"
    assert main(extract_args(tiny_root, sky, model_dir, out)) == 0
    config = tmp_path / "tiny.json"
    config.write_text(get_config("student", **TINY_MODEL).to_json())
    run = tmp_path / "run"
    assert main(["train", "--data-root", str(tiny_root), "--config", str(config), "--iters", "2", "--batch-size",
                 "2", "--val-every", "0", "--no-progress", "--out", str(run), "--view-features", str(out)]) == 0
    info = json.loads((run / "run.json").read_text())
    assert info["features_read"]["views"] == str(out.resolve())
    store = FeatureStore(out, dim=768)
    assert store.get("scanB", "b1").shape == (36, 768)


def test_clip_tower_and_refused_logits(tiny_root, sky, tmp_path, capsys):
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    torch.manual_seed(0)
    cfg = CLIPVisionConfig(image_size=32, patch_size=16, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                           num_attention_heads=4, projection_dim=16)
    folder = tmp_path / "clip"
    CLIPVisionModelWithProjection(cfg).save_pretrained(folder)
    out = tmp_path / "clip.hdf5"
    assert main(extract_args(tiny_root, sky, folder, out, "--scans", "scanB")) == 0
    assert "no preprocessor_config.json: transformers' clip defaults at image_size 32" in capsys.readouterr().out
    with h5py.File(out, "r") as h5:
        assert sorted(h5.keys()) == KEYS[5:] and h5["scanB_b0"].shape == (36, 16)
    assert main(extract_args(tiny_root, sky, folder, tmp_path / "c2.hdf5", "--logits")) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "has no classification head" in err


def test_preprocessing_follows_the_model_config(tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    (folder / "preprocessor_config.json").write_text(json.dumps({
        "size": {"shortest_edge": 12}, "do_center_crop": True, "crop_size": {"height": 10, "width": 10},
        "resample": 3, "image_mean": [0.1, 0.2, 0.3], "image_std": [0.5, 0.5, 0.5]}))
    pre, source = read_preprocess(folder, "clip", {})
    assert pre == Preprocess(shortest=12, crop=(10, 10), resample="bicubic", mean=(0.1, 0.2, 0.3),
                             std=(0.5, 0.5, 0.5))
    x = pre(torch.full((2, 24, 32, 3), 255.0))
    assert x.shape == (2, 3, 10, 10) and torch.allclose(x[:, 1], torch.full((2, 10, 10), 1.6))


def _partial(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def test_resumes_after_a_kill(tiny_root, sky, tmp_path, capsys):
    model_dir = vit(tmp_path / "vit")
    whole = tmp_path / "whole.hdf5"
    assert main(extract_args(tiny_root, sky, model_dir, whole)) == 0
    out = tmp_path / "killed.hdf5"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    args = extract_args(tiny_root, sky, model_dir, out)
    # slow each viewpoint down so that the kill lands mid-run
    code = ("import sys, time, qad.data.extract as x; f = x._save_npy\n"
            "def slow(*a): f(*a); time.sleep(0.3)\n"
            "x._save_npy = slow\nfrom qad.cli import main; sys.exit(main(sys.argv[1:]))")
    proc = subprocess.Popen([sys.executable, "-c", code, *args], env=env)
    partial = _partial(out)
    deadline = time.time() + 60
    while time.time() < deadline and len(list(partial.glob("*.npy"))) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    done = sorted(p.stem for p in partial.glob("*.npy"))
    assert 2 <= len(done) < len(KEYS) and not out.exists()
    for p in partial.glob("*.npy"):  # every key there is whole
        assert np.load(p).shape == (36, 32)
    capsys.readouterr()
    assert main(args) == 0
    assert f"resumed: {len(done)} viewpoints" in capsys.readouterr().out
    with h5py.File(out, "r") as a, h5py.File(whole, "r") as b:
        assert sorted(a.keys()) == KEYS
        for key in KEYS:
            assert np.allclose(a[key][()], b[key][()], atol=1e-5)
    assert not partial.exists()


def test_resume_with_other_options_is_refused(tiny_root, sky, tmp_path, capsys):
    model_dir = vit(tmp_path / "vit")
    out = tmp_path / "v.hdf5"
    partial = _partial(out)
    partial.mkdir()
    (partial / "options.json").write_text(json.dumps({"width": 1}))
    assert main(extract_args(tiny_root, sky, model_dir, out)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "partial extraction made with other options" in err and "width" in err


def _refused(capsys, argv, *parts) -> str:
    capsys.readouterr()  # what building the arguments printed (a model saved)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    for part in parts:
        assert part in err, err
    return err


def test_missing_faces_are_refused_before_any_work(tiny_root, sky, tmp_path, capsys):
    (sky / "scanB" / "matterport_skybox_images" / "b2_skybox4_sami.jpg").unlink()
    out = tmp_path / "v.hdf5"
    _refused(capsys, extract_args(tiny_root, sky, vit(tmp_path / "vit"), out),
             "[scanB_b2]", "missing skybox faces: b2_skybox4_sami.jpg")
    assert not out.exists() and not _partial(out).exists()


def test_wrong_image_size_is_refused(tiny_root, sky, tmp_path, capsys):
    bad = sky / "scanA" / "matterport_skybox_images" / "a0_skybox2_sami.jpg"
    Image.fromarray(np.zeros((16, 12, 3), np.uint8)).save(bad, "JPEG")
    out = tmp_path / "v.hdf5"
    _refused(capsys, extract_args(tiny_root, sky, vit(tmp_path / "vit"), out), str(bad), "[scanA_a0]",
             "skybox face is 12 x 16")
    assert not out.exists() and not _partial(out).exists()


def test_unreadable_image_is_refused(tiny_root, sky, tmp_path, capsys):
    bad = sky / "scanA" / "matterport_skybox_images" / "a0_skybox0_sami.jpg"
    bad.write_bytes(b"\xff\xd8 truncated")
    out = tmp_path / "v.hdf5"
    _refused(capsys, extract_args(tiny_root, sky, vit(tmp_path / "vit"), out), str(bad), "cannot read image")
    assert not out.exists() and not _partial(out).exists()


def test_model_folder_without_weights_is_refused(tiny_root, sky, tmp_path, capsys):
    folder = vit(tmp_path / "vit")
    (folder / "model.safetensors").unlink()
    (folder / "pytorch_model.bin").write_bytes(b"pickled")
    out = tmp_path / "v.hdf5"
    _refused(capsys, extract_args(tiny_root, sky, folder, out), str(folder), "no weights",
             "model.safetensors", "pytorch_model.bin is pickled and not loaded")
    _refused(capsys, extract_args(tiny_root, sky, tmp_path / "nowhere", out), "model folder not found")
    assert not out.exists()


def test_unsupported_architecture_is_refused(tiny_root, sky, tmp_path, capsys):
    folder = vit(tmp_path / "vit")
    cfg = json.loads((folder / "config.json").read_text())
    cfg["architectures"] = ["ResNetForImageClassification"]
    (folder / "config.json").write_text(json.dumps(cfg))
    _refused(capsys, extract_args(tiny_root, sky, folder, tmp_path / "v.hdf5"),
             "'ResNetForImageClassification' is not supported")


def test_strip_layout_and_existing_output(tiny_root, tmp_path, capsys):
    sky = skyboxes(tmp_path / "strips", strip=True)
    model_dir = vit(tmp_path / "vit", labels=None, preprocessor=False)
    out = tmp_path / "v.hdf5"
    cfg = ExtractConfig(tiny_root, sky, model_dir, out, camera=Camera(32, 24), face_size=16, progress=False)
    res = extract_features(cfg)
    assert res.keys == len(KEYS) and res.width == 32 and res.computed == len(KEYS)
    assert "vit defaults at image_size 32" in res.preprocess
    _refused(capsys, extract_args(tiny_root, sky, model_dir, out), "exists (--force rewrites it)")
    assert main(extract_args(tiny_root, sky, model_dir, out, "--force")) == 0
    assert sorted(GraphStore(tiny_root, cache=None).scans()) == ["scanA", "scanB"]


def test_object_features_from_box_crops(tiny_root, sky, tmp_path, capsys):
    from qad.data.feature_builder import box_direction
    from qad.data.features import ObjectFeatureStore

    model_dir = vit(tmp_path / "vit")
    out, objects = tmp_path / "v.hdf5", tmp_path / "objects.hdf5"
    assert main(extract_args(tiny_root, sky, model_dir, out, "--objects", str(objects), "--logits")) == 0
    assert "object features of 4 boxed objects" in capsys.readouterr().out
    with h5py.File(objects, "r") as h5:
        assert sorted(h5.keys()) == ["scanA_a2", "scanA_a3", "scanB_b1", "scanB_b2"]  # boxed viewpoints only
    store = ObjectFeatureStore(objects)
    rec = store._mem["scanB_b1"]
    assert rec.obj_ids == ["3"] and rec.feats.shape == (1, 42)
    assert np.allclose(rec.sizes, [[80, 60]])  # the largest box, (100, 120, 80, 60) in view 13
    heading, elevation = box_direction(np.array([13]), 100, 120, 80, 60)
    assert np.allclose(rec.directions, [[heading[0], elevation[0]]], atol=1e-6)
    # the crop by hand: the box scaled to the 32 x 24 view is columns 5-8, rows 6-8
    model = ImageModel(model_dir)
    conn = json.loads((tiny_root / "connectivity" / "scanB_connectivity.json").read_text())
    pose = next(r["pose"] for r in conn if r["image_id"] == "b1")
    view = render_36(load_skybox(sky, "scanB", "b1", 16), Camera(32, 24), pose_rotation(pose), as_uint8=False)[13]
    want = model(view.round()[6:9, 5:9].unsqueeze(0), logits=True).numpy()
    assert np.allclose(rec.feats, want, atol=1e-4)
    with h5py.File(out, "r") as h5:
        assert not np.allclose(h5["scanB_b1"][13], rec.feats[0])  # the crop, not the whole view


def test_objects_without_boxes_are_refused(tiny_root, sky, tmp_path, capsys):
    import shutil

    shutil.rmtree(tiny_root / "REVERIE" / "BBox")
    out, objects = tmp_path / "v.hdf5", tmp_path / "objects.hdf5"
    _refused(capsys, extract_args(tiny_root, sky, vit(tmp_path / "vit"), out, "--objects", str(objects)),
             "--objects: the root has no REVERIE boxes")
    assert not out.exists() and not objects.exists()
