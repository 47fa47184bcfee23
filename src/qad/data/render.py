"""The Matterport3D Simulator's views, rendered from a viewpoint's six skybox faces (numpy in, torch inside).

What the simulator does (peteanderson80/Matterport3DSimulator, src/lib/MatterSim.cpp, NavGraph.cpp and the
shaders), and this module does the same in closed form, batched, on the CPU or a GPU:

- Images: ``<scan>/matterport_skybox_images/<viewpoint>_skybox_small.jpg``, the six faces side by side, each
  the dataset's 1024-pixel ``<viewpoint>_skybox<i>_sami.jpg`` downsized to 512 with OpenCV's area filter
  (scripts/downsize_skybox.py). Face ``i`` of the strip is bound to the GL cube-map target
  ``+X: 2, -X: 4, +Y: 0, -Y: 5, +Z: 1, -Z: 3``; image row 0 is the texture's t = 0.
- Geometry: a unit cube whose vertex is its own cube-map coordinate, drawn through ``P * V * R``: ``R`` the
  rotation of the viewpoint's 4x4 ``pose`` (row-major in the connectivity file), ``V = Rx(elevation - pi/2)
  * Rz(pi + heading)`` (positive heading turns right, positive elevation looks up) and ``P`` glm's
  ``perspective(vfov, width / height)``. So a pixel's cube-map direction is ``(V R)^-1`` of its camera ray.
- Output: ``glReadPixels`` rows bottom-up into an OpenCV image, so image row ``r`` is the GL window row
  ``r`` counted from the bottom; channels as loaded (the simulator's ``state.rgb`` is BGR: its faces come
  from ``cv::imread``; here they are what the caller passes, RGB from PIL).
- Filtering: ``GL_LINEAR`` magnification and minification (no mipmaps), ``GL_CLAMP_TO_EDGE``, no seamless
  cube-map filtering: bilinear within one face, the edge texel repeated.
- The 36 discretized views (DUET's and HAMT's feature scripts): view ``ix`` at heading ``(ix % 12) * 30``
  degrees and elevation ``(ix // 12 - 1) * 30`` degrees, rendered 640 x 480 with a 60-degree VFOV.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..errors import DataError
from .geometry import NUM_VIEWS
from .geometry import view_angles as grid_angles

# GL cube-map targets in GL's order (+X, -X, +Y, -Y, +Z, -Z) -> the Matterport skybox face index
GL_TO_SKYBOX = (2, 4, 0, 5, 1, 3)
SKYBOX_FACES = 6
SAMI = "{viewpoint}_skybox{face}_sami.jpg"  # the dataset's six faces
SMALL = "{viewpoint}_skybox_small.jpg"  # the simulator's strip of six downsized faces
SIM_FACE = 512  # the simulator's face size (scripts/downsize_skybox.py)


@dataclass(frozen=True)
class Camera:
    """The simulator's camera: ``width`` x ``height`` pixels, vertical field of view ``vfov`` (radians).
    The default is the one DUET's and HAMT's feature files were rendered with (the simulator's own default
    is 320 x 240 at 0.8 rad)."""

    width: int = 640
    height: int = 480
    vfov: float = math.radians(60)

    def __post_init__(self):
        if self.width < 1 or self.height < 1 or not 0 < self.vfov < math.pi:
            raise ValueError(f"bad camera {self}: width, height >= 1 and 0 < vfov < pi needed")


def discrete_views() -> tuple[np.ndarray, np.ndarray]:
    """Heading and elevation (radians) of the 36 discretized views, ordered ``12 * e + h``."""
    heading, elevation = grid_angles(np.arange(NUM_VIEWS))
    return np.asarray(heading, dtype=np.float64), np.asarray(elevation, dtype=np.float64)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def view_matrix(heading: float, elevation: float) -> np.ndarray:
    """The simulator's 3x3 view rotation (world -> camera; the camera looks down -z)."""
    return _rot_x(elevation - math.pi / 2) @ _rot_z(math.pi + heading)


def pose_rotation(pose) -> np.ndarray:
    """The 3x3 rotation of a connectivity record's 16-number row-major ``pose``."""
    arr = np.asarray(pose, dtype=np.float64).reshape(4, 4)
    return arr[:3, :3]


def camera_rays(camera: Camera) -> np.ndarray:
    """``[height, width, 3]`` camera-space ray of each output pixel (row 0 is GL's bottom row, as the
    simulator's ``glReadPixels`` into an OpenCV image gives it)."""
    t = math.tan(camera.vfov / 2)
    aspect = camera.width / camera.height
    x = ((np.arange(camera.width) + 0.5) / camera.width * 2 - 1) * t * aspect
    y = ((np.arange(camera.height) + 0.5) / camera.height * 2 - 1) * t
    rays = np.empty((camera.height, camera.width, 3))
    rays[..., 0] = x[None, :]
    rays[..., 1] = y[:, None]
    rays[..., 2] = -1.0
    return rays


def view_directions(camera: Camera, headings, elevations, rotation=None) -> np.ndarray:
    """``[n, height, width, 3]`` cube-map direction of every pixel of ``n`` views of a viewpoint whose pose
    rotation is ``rotation`` (3x3, default identity)."""
    rot = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    rays = camera_rays(camera)
    out = []
    for h, e in zip(np.atleast_1d(headings), np.atleast_1d(elevations)):
        to_cube = np.linalg.inv(view_matrix(float(h), float(e)) @ rot)
        out.append(rays @ to_cube.T)
    return np.stack(out)


def centre_direction(heading: float, elevation: float, rotation=None) -> np.ndarray:
    """The unit cube-map direction the centre of a view looks along (closed form of ``view_directions``)."""
    rot = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    world = np.array(
        [-math.sin(heading) * math.cos(elevation), -math.cos(heading) * math.cos(elevation), -math.sin(elevation)]
    )
    d = np.linalg.solve(rot, world)
    return d / np.linalg.norm(d)


# per GL face: the axis and sign of sc and tc (OpenGL 4.6 spec, table 8.19)
_S_AXIS = (2, 2, 0, 0, 0, 0)
_S_SIGN = (-1.0, 1.0, 1.0, 1.0, 1.0, -1.0)
_T_AXIS = (1, 1, 2, 2, 1, 1)
_T_SIGN = (-1.0, -1.0, 1.0, -1.0, -1.0, -1.0)


def cube_lookup(directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """GL's cube-map face selection: ``(face, s, t)`` of each direction, face in GL order (+X, -X, +Y, -Y, +Z,
    -Z), s and t in [0, 1]. The major axis is the largest |component|, ties going to X, then Y (as Mesa)."""
    axis = directions.abs().argmax(dim=-1, keepdim=True)  # the first of equal maxima: X, then Y
    major = directions.gather(-1, axis)
    face = (2 * axis + (major < 0).long()).squeeze(-1)
    dev = directions.device
    s_axis = torch.tensor(_S_AXIS, device=dev)[face].unsqueeze(-1)
    t_axis = torch.tensor(_T_AXIS, device=dev)[face].unsqueeze(-1)
    s_sign = torch.tensor(_S_SIGN, device=dev, dtype=directions.dtype)[face]
    t_sign = torch.tensor(_T_SIGN, device=dev, dtype=directions.dtype)[face]
    ma = major.squeeze(-1).abs()
    s = (s_sign * directions.gather(-1, s_axis).squeeze(-1) / ma + 1) / 2
    t = (t_sign * directions.gather(-1, t_axis).squeeze(-1) / ma + 1) / 2
    return face, s, t


def _pack(faces: torch.Tensor) -> torch.Tensor:
    """``[6, S, S, C]`` uint8 (C <= 3) -> ``[6 * S * S]`` int32, the channels in one word (one gather, not C)."""
    flat = faces.reshape(-1, faces.shape[-1]).to(torch.int32)
    word = flat[:, 0].clone()
    for c in range(1, flat.shape[1]):
        word |= flat[:, c] << (8 * c)
    return word


def _unpack(word: torch.Tensor, channels: int) -> torch.Tensor:
    return torch.stack([((word >> (8 * c)) & 255) for c in range(channels)], dim=-1).to(torch.float32)


def sample_cube(faces: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Bilinear GL_LINEAR / GL_CLAMP_TO_EDGE lookup of ``faces`` ``[6, S, S, C]`` (GL order, row 0 = t 0) at
    ``directions`` ``[..., 3]``: float ``[..., C]``."""
    size, channels = faces.shape[1], faces.shape[-1]
    packed = faces.dtype == torch.uint8 and channels <= 3
    table = _pack(faces) if packed else faces.reshape(-1, channels).to(torch.float32)
    face, s, t = cube_lookup(directions)
    u = s * size - 0.5
    v = t * size - 0.5
    u0 = torch.floor(u)
    v0 = torch.floor(v)
    fu = (u - u0).unsqueeze(-1)
    fv = (v - v0).unsqueeze(-1)
    base = face * (size * size)
    cols = u0.long().clamp_(0, size - 1), (u0.long() + 1).clamp_(0, size - 1)
    rows = v0.long().clamp_(0, size - 1) * size, (v0.long() + 1).clamp_(0, size - 1) * size

    def texel(row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
        got = table[base + row + col]
        return _unpack(got, channels) if packed else got

    top = torch.lerp(texel(rows[0], cols[0]), texel(rows[0], cols[1]), fu)
    bottom = torch.lerp(texel(rows[1], cols[0]), texel(rows[1], cols[1]), fu)
    return torch.lerp(top, bottom, fv)


def gl_faces(skybox: np.ndarray) -> np.ndarray:
    """Skybox faces ``[6, S, S, C]`` in the dataset's order (0 top, 1-4 sides, 5 bottom) -> GL target order."""
    return np.ascontiguousarray(skybox[list(GL_TO_SKYBOX)])


def render_views(
    skybox: np.ndarray,
    headings,
    elevations,
    camera: Camera = Camera(),
    rotation=None,
    device: str | torch.device = "cpu",
    as_uint8: bool = True,
    chunk: int = 6,
) -> np.ndarray | torch.Tensor:
    """Render views of one viewpoint: ``skybox`` ``[6, S, S, C]`` uint8 faces in the dataset's order,
    ``headings``/``elevations`` in radians (any length n), ``rotation`` the viewpoint's pose rotation.
    Returns ``[n, height, width, C]``: uint8 numpy (rounded as GL writes an 8-bit frame) when ``as_uint8``,
    else a float32 torch tensor in [0, 255] on ``device``. ``chunk`` views at a time bound the memory (about
    40 MB a 640 x 480 view)."""
    heads, elevs = np.atleast_1d(headings), np.atleast_1d(elevations)
    faces = torch.as_tensor(gl_faces(np.asarray(skybox))).to(device)
    parts = []
    for k in range(0, len(heads), max(chunk, 1)):
        dirs = view_directions(camera, heads[k : k + chunk], elevs[k : k + chunk], rotation)
        parts.append(sample_cube(faces, torch.as_tensor(dirs, dtype=torch.float32).to(device)))
    img = torch.cat(parts)
    if not as_uint8:
        return img
    return img.round().clamp(0, 255).to(torch.uint8).cpu().numpy()


def render_36(
    skybox: np.ndarray, camera: Camera = Camera(), rotation=None, device: str | torch.device = "cpu", **kw
) -> np.ndarray | torch.Tensor:
    """The 36 discretized views of a viewpoint, ordered ``12 * e + h`` (see ``render_views``)."""
    heading, elevation = discrete_views()
    return render_views(skybox, heading, elevation, camera, rotation, device, **kw)


# ---- reading a viewpoint's skybox ----------------------------------------------------------------------


def skybox_dir(skybox_root: str | os.PathLike, scan: str) -> Path:
    """A scan's skybox folder: ``<root>/<scan>/matterport_skybox_images`` (the dataset's and the simulator's
    layout), else ``<root>/<scan>``."""
    root = Path(skybox_root)
    nested = root / scan / "matterport_skybox_images"
    return nested if nested.is_dir() else root / scan


def area_downsize(face: np.ndarray, size: int) -> np.ndarray:
    """A face downsized by an integer factor with a box (area) filter, rounded to uint8 (OpenCV's INTER_AREA
    at an integer ratio, as the simulator's downsize script made its 512-pixel faces)."""
    k = face.shape[0] // size
    if k * size != face.shape[0]:
        raise ValueError(f"face of {face.shape[0]} pixels cannot be area-downsized to {size}")
    if k == 1:
        return face
    blocks = face.reshape(size, k, size, k, -1).astype(np.float64).mean(axis=(1, 3))
    return np.floor(blocks + 0.5).astype(np.uint8)


def _read_image(path: Path, record: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except FileNotFoundError:
        raise DataError(path, "skybox image not found", record=record) from None
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise DataError(path, f"cannot read image: {exc}", record=record) from None


def find_skybox(skybox_root: str | os.PathLike, scan: str, viewpoint: str) -> list[Path]:
    """A viewpoint's skybox files: its six ``<viewpoint>_skybox<i>_sami.jpg`` when all are there, else the
    simulator's ``<viewpoint>_skybox_small.jpg`` strip; a DataError naming what is missing otherwise."""
    folder = skybox_dir(skybox_root, scan)
    sami = [folder / SAMI.format(viewpoint=viewpoint, face=i) for i in range(SKYBOX_FACES)]
    found = [p.is_file() for p in sami]
    if all(found):
        return sami
    small = folder / SMALL.format(viewpoint=viewpoint)
    if small.is_file():
        return [small]
    missing = [p.name for p, ok in zip(sami, found) if not ok]
    where = sami[found.index(False)] if any(found) else folder
    raise DataError(where, f"missing skybox faces: {', '.join(missing)} (and no {small.name})", f"{scan}_{viewpoint}")


def load_skybox(skybox_root: str | os.PathLike, scan: str, viewpoint: str, face_size: int | None = SIM_FACE):
    """The six faces ``[6, S, S, 3]`` uint8 RGB of a viewpoint, in the dataset's order, from ``find_skybox``'s
    files. ``face_size`` (default 512, the simulator's) area-downsizes larger faces by an integer factor; None
    keeps them as they are. Missing faces, unreadable images and wrong sizes raise one DataError naming the
    file and ``<scan>_<viewpoint>``."""
    record = f"{scan}_{viewpoint}"
    files = find_skybox(skybox_root, scan, viewpoint)
    faces: list[np.ndarray] = []
    if len(files) == SKYBOX_FACES:
        for path in files:
            img = _read_image(path, record)
            if img.shape[0] != img.shape[1] or (faces and img.shape != faces[0].shape):
                want = f"{faces[0].shape[0]} x {faces[0].shape[0]}" if faces else "square"
                raise DataError(path, f"skybox face is {img.shape[1]} x {img.shape[0]}, expected {want}", record)
            faces.append(img)
    else:
        strip = _read_image(files[0], record)
        h, w = strip.shape[:2]
        if w != SKYBOX_FACES * h:
            raise DataError(files[0], f"skybox strip is {w} x {h}, expected 6 square faces side by side", record)
        faces = [strip[:, i * h : (i + 1) * h] for i in range(SKYBOX_FACES)]
    if face_size is not None and faces[0].shape[0] > face_size:
        try:
            faces = [area_downsize(f, face_size) for f in faces]
        except ValueError as exc:
            raise DataError(files[0], str(exc), record) from None
    return np.stack(faces)
