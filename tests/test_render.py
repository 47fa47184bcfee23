"""qad.data.render: the simulator's views from skybox faces, held to a recorded run of the real simulator
(tests/fixtures/render/views.npz, made by tools/render_check.py) and to closed-form checks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from qad.data.render import (
    Camera,
    area_downsize,
    centre_direction,
    cube_lookup,
    discrete_views,
    load_skybox,
    pose_rotation,
    render_36,
    render_views,
    view_directions,
)
from qad.errors import DataError

FIXTURE = Path(__file__).parent / "fixtures" / "render" / "views.npz"


def psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return math.inf if mse == 0 else 10 * math.log10(255**2 / mse)


def test_equals_the_simulator_at_every_view():
    rec = np.load(FIXTURE)
    w, h, vfov = rec["camera"]
    cam = Camera(int(w), int(h), float(vfov))
    ours = render_views(rec["faces"][0], rec["headings"], rec["elevations"], cam, pose_rotation(rec["poses"][0]))
    sim = rec["sim"][0]
    assert ours.shape == sim.shape == (40, 48, 64, 3)
    for v in range(len(sim)):
        err = np.abs(ours[v].astype(int) - sim[v].astype(int)).max()
        assert err <= 2 and psnr(ours[v], sim[v]) >= 40, (v, err)
    # the check can fail: a view turned the other way, or rendered upside down, is far off
    flipped = render_views(rec["faces"][0], -rec["headings"], rec["elevations"], cam, pose_rotation(rec["poses"][0]))
    assert psnr(flipped[1], sim[1]) < 25
    assert psnr(ours[14][::-1], sim[14]) < 25


def test_36_views_are_the_grid():
    heading, elevation = discrete_views()
    assert np.allclose(heading[:12], np.radians(np.arange(12) * 30))
    assert np.allclose(heading, np.tile(heading[:12], 3))
    assert np.allclose(elevation, np.radians(np.repeat([-30, 0, 30], 12)))


def _rotation():
    pose = np.eye(4)
    c, s = math.cos(0.4), math.sin(0.4)
    pose[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[-1, 0, 0], [0, 0, -1], [0, -1, 0]])
    return pose_rotation(pose.reshape(-1))


def test_centre_pixel_looks_along_its_view():
    rot = _rotation()
    heading, elevation = discrete_views()
    dirs = view_directions(Camera(65, 49), heading, elevation, rot)[:, 24, 32]
    for ix in range(36):
        d = dirs[ix] / np.linalg.norm(dirs[ix])
        assert np.allclose(d, centre_direction(heading[ix], elevation[ix], rot), atol=1e-9)
        world = rot @ d  # heading/elevation read back from the direction, the simulator's convention
        assert math.isclose(-math.asin(world[2]), elevation[ix], abs_tol=1e-9)
        got = math.atan2(-world[0], -world[1]) % (2 * math.pi)
        assert math.isclose(got, heading[ix], abs_tol=1e-9) or math.isclose(abs(got - heading[ix]), 2 * math.pi)


def test_positive_heading_turns_right_and_elevation_looks_up():
    cam = Camera(64, 48)
    rot = _rotation()
    base = view_directions(cam, [1.0], [0.0], rot)[0]
    turned = centre_direction(1.0 + 0.1, 0.0, rot)
    cols = base[24] / np.linalg.norm(base[24], axis=-1, keepdims=True)
    assert int(np.argmax(cols @ turned)) > 32  # what lies right of the centre comes to the centre
    up = centre_direction(1.0, 0.1, rot)
    rows = base[:, 32] / np.linalg.norm(base[:, 32], axis=-1, keepdims=True)
    assert int(np.argmax(rows @ up)) < 24  # looking up brings the image's upper rows to the centre


def test_cube_lookup_follows_gl_table():
    d = torch.tensor([[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1], [1, 0.5, -0.9]])
    face, s, t = cube_lookup(d)
    assert face.tolist() == [0, 1, 2, 3, 4, 5, 0]
    assert torch.allclose(s[:6], torch.full((6,), 0.5)) and torch.allclose(t[:6], torch.full((6,), 0.5))
    # +X: s = (-z/x + 1)/2, t = (-y/x + 1)/2
    assert math.isclose(float(s[6]), 0.95, abs_tol=1e-6) and math.isclose(float(t[6]), 0.25, abs_tol=1e-6)


def test_constant_faces_show_the_face_looked_at():
    faces = np.zeros((6, 4, 4, 3), np.uint8)
    faces[..., 0] = (np.arange(6) * 40)[:, None, None]
    rot = _rotation()  # the dataset's axes: face 0 up, 5 down
    up = render_views(faces, [0.0], [1.2], Camera(9, 9, 0.2), rot)[0]
    down = render_views(faces, [0.0], [-1.2], Camera(9, 9, 0.2), rot)[0]
    assert up[4, 4, 0] == 0 and down[4, 4, 0] == 200
    sides = render_36(faces, Camera(9, 9, 0.2), rot)[12:24, 4, 4, 0]
    assert set(sides.tolist()) <= {40, 80, 120, 160} and len(set(sides.tolist())) == 4


def test_float_output_and_batch_shape():
    faces = np.random.default_rng(0).integers(0, 255, (6, 8, 8, 3), dtype=np.uint8)
    img = render_views(faces, [0.1, 0.2, 0.3], [0.0, 0.1, -0.1], Camera(10, 6), as_uint8=False)
    assert isinstance(img, torch.Tensor) and img.shape == (3, 6, 10, 3) and img.dtype == torch.float32
    assert float(img.min()) >= 0 and float(img.max()) <= 255


def _write_faces(folder: Path, vp: str, size: int = 8, n: int = 6, strip: bool = False):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(1)
    faces = rng.integers(0, 255, (6, size, size, 3), dtype=np.uint8)
    if strip:
        Image.fromarray(np.concatenate(list(faces), axis=1)).save(folder / f"{vp}_skybox_small.jpg", format="PNG")
    else:
        for i in range(n):
            Image.fromarray(faces[i]).save(folder / f"{vp}_skybox{i}_sami.jpg", format="PNG")
    return faces


def test_load_skybox_layouts(tmp_path):
    faces = _write_faces(tmp_path / "scanA" / "matterport_skybox_images", "vp1")
    assert np.array_equal(load_skybox(tmp_path, "scanA", "vp1"), faces)
    strip = _write_faces(tmp_path / "scanB", "vp2", strip=True)  # <root>/<scan>/ directly, the simulator's strip
    assert np.array_equal(load_skybox(tmp_path, "scanB", "vp2"), strip)
    assert load_skybox(tmp_path, "scanA", "vp1", face_size=4).shape == (6, 4, 4, 3)


def test_area_downsize_is_a_box_mean():
    face = np.arange(16, dtype=np.uint8).reshape(4, 4, 1)
    assert area_downsize(face, 2)[..., 0].tolist() == [[3, 5], [11, 13]]  # means 2.5, 4.5, ... rounded half up


def test_missing_face_is_refused(tmp_path):
    _write_faces(tmp_path / "scanA", "vp1", n=5)
    with pytest.raises(DataError, match=r"scanA_vp1\]: missing skybox faces: vp1_skybox5_sami.jpg"):
        load_skybox(tmp_path, "scanA", "vp1")
    with pytest.raises(DataError, match="missing skybox faces"):
        load_skybox(tmp_path, "scanA", "nope")


def test_wrong_face_size_is_refused(tmp_path):
    folder = tmp_path / "scanA"
    _write_faces(folder, "vp1")
    Image.fromarray(np.zeros((8, 6, 3), np.uint8)).save(folder / "vp1_skybox3_sami.jpg", format="PNG")
    with pytest.raises(DataError, match=r"vp1_skybox3_sami.jpg \[scanA_vp1\]: skybox face is 6 x 8"):
        load_skybox(tmp_path, "scanA", "vp1")
    Image.fromarray(np.zeros((8, 40, 3), np.uint8)).save(folder / "vp2_skybox_small.jpg", format="PNG")
    with pytest.raises(DataError, match="skybox strip is 40 x 8"):
        load_skybox(tmp_path, "scanA", "vp2")


def test_unreadable_image_is_refused(tmp_path):
    folder = tmp_path / "scanA"
    _write_faces(folder, "vp1")
    (folder / "vp1_skybox2_sami.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(DataError, match=r"vp1_skybox2_sami.jpg \[scanA_vp1\]: cannot read image"):
        load_skybox(tmp_path, "scanA", "vp1")
