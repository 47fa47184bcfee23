"""View features from skybox images: the 36 views of each viewpoint rendered as the simulator renders them
(qad.data.render), through an image model from a local folder, into a DUET-layout HDF5 file.

The file holds one dataset ``<scan>_<viewpoint>`` of float32 ``[36, D]`` per included viewpoint of the data root
(views ordered ``12 * e + h``), with the model's logits appended where asked and the model has a head (DUET's
ViT-B/16 files: 768 features + 1000 ImageNet logits). Models: transformers' ``ViTModel`` and
``ViTForImageClassification`` (the final layer-normed [CLS] token, as timm's ``forward_features`` gave DUET;
logits from the classifier), ``CLIPVisionModel`` (its pooled output) and ``CLIPVisionModelWithProjection`` (the
projected image embedding), read from a folder holding ``config.json`` and safetensors weights; nothing is
downloaded and nothing is unpickled. Preprocessing is the model's own ``preprocessor_config.json`` (resize,
centre crop, rescale, normalisation), done in torch.

Resuming: each viewpoint's features are written, whole, to ``<out>.partial/<key>.npy`` (a temp file renamed
into place) as soon as they are computed; a run that is killed leaves only whole keys there, and the next run
with the same options skips them. The HDF5 file is assembled from them at the end and renamed into place, then
the partial folder is removed.

Object features (``objects``, where the root has REVERIE boxes): each object boxed around a viewpoint is cropped
from the rendered view of its largest box (boxes are in 640 x 480 views, scaled to the camera), run through the
same model, and written in the REVERIE/DUET object layout (qad.data.features): rows ordered by box area, with the
box centre's ``directions`` and the box ``sizes`` as ``qad features build`` writes them.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import ConfigError, DataError
from ..paths import atomic_write_bytes, read_json
from .feature_builder import scan_object_features
from .features import _atomic_h5, feature_key
from .geometry import NUM_VIEWS
from .graph import GraphStore
from .objects import IMAGE_H, IMAGE_W, BBoxIndex, ObjectBox
from .render import Camera, find_skybox, load_skybox, pose_rotation, render_36

SUPPORTED = {
    "ViTModel": "vit",
    "ViTForImageClassification": "vit",
    "CLIPVisionModel": "clip",
    "CLIPVisionModelWithProjection": "clip",
}
WEIGHTS = ("model.safetensors", "model.safetensors.index.json")
# transformers' defaults where a folder has no preprocessor_config.json
DEFAULT_MEAN = {"vit": (0.5, 0.5, 0.5), "clip": (0.48145466, 0.4578275, 0.40821073)}
DEFAULT_STD = {"vit": (0.5, 0.5, 0.5), "clip": (0.26862954, 0.26130258, 0.27577711)}
RESAMPLE = {0: "nearest", 2: "bilinear", 3: "bicubic"}  # PIL's resample codes


@dataclass(frozen=True)
class Preprocess:
    """Resize (to ``size`` (h, w), or the shortest edge to ``shortest`` keeping the aspect), centre crop to
    ``crop`` (h, w), scale by ``rescale`` and normalise by ``mean``/``std`` (per RGB channel)."""

    size: tuple[int, int] | None = None
    shortest: int | None = None
    crop: tuple[int, int] | None = None
    resample: str = "bilinear"
    rescale: float = 1 / 255
    mean: tuple[float, ...] = (0.5, 0.5, 0.5)
    std: tuple[float, ...] = (0.5, 0.5, 0.5)

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """``images`` ``[n, H, W, 3]`` in 0..255 (uint8 or float) -> ``[n, 3, h, w]`` float32 model input."""
        x = images.permute(0, 3, 1, 2).to(torch.float32)
        if self.size is not None or self.shortest is not None:
            h, w = x.shape[-2:]
            if self.size is not None:
                out = self.size
            else:
                edge = int(self.shortest or 0)
                out = (edge, round(w * edge / h)) if h <= w else (round(h * edge / w), edge)
            if tuple(out) != (h, w):
                smooth = self.resample in ("bilinear", "bicubic")
                kw: dict[str, Any] = {"antialias": True, "align_corners": False} if smooth else {}
                x = torch.nn.functional.interpolate(x, size=tuple(out), mode=self.resample, **kw)
        if self.crop is not None:
            ch, cw = self.crop
            h, w = x.shape[-2:]
            top, left = max((h - ch) // 2, 0), max((w - cw) // 2, 0)
            x = x[..., top : top + ch, left : left + cw]
        x = x.clamp(0, 255) * self.rescale
        mean = torch.tensor(self.mean, dtype=x.dtype, device=x.device).view(1, -1, 1, 1)
        std = torch.tensor(self.std, dtype=x.dtype, device=x.device).view(1, -1, 1, 1)
        return (x - mean) / std


def _pair(value, what: Path) -> tuple[int, int]:
    if isinstance(value, int):
        return value, value
    if isinstance(value, dict) and "height" in value and "width" in value:
        return int(value["height"]), int(value["width"])
    raise DataError(what, f"cannot read an image size from {value!r}")


def read_preprocess(folder: Path, family: str, config: dict) -> tuple[Preprocess, str]:
    """The model's preprocessing from its folder's ``preprocessor_config.json``, else transformers' defaults for
    the family at the config's ``image_size``; and where it came from (one line)."""
    path = folder / "preprocessor_config.json"
    if not path.is_file():
        side = int(config.get("image_size", 224))
        crop = (side, side) if family == "clip" else None
        pre = Preprocess(
            size=(side, side) if family == "vit" else None,
            shortest=side if family == "clip" else None,
            crop=crop,
            resample="bicubic" if family == "clip" else "bilinear",
            mean=DEFAULT_MEAN[family],
            std=DEFAULT_STD[family],
        )
        return pre, f"no {path.name}: transformers' {family} defaults at image_size {side}"
    cfg = read_json(path)
    if not isinstance(cfg, dict):
        raise DataError(path, "expected a JSON object")
    size = shortest = None
    if cfg.get("do_resize", True) and "size" in cfg:
        raw = cfg["size"]
        if isinstance(raw, dict) and "shortest_edge" in raw:
            shortest = int(raw["shortest_edge"])
        else:
            size = _pair(raw, path)
    crop = _pair(cfg["crop_size"], path) if cfg.get("do_center_crop") and "crop_size" in cfg else None
    resample = RESAMPLE.get(int(cfg.get("resample", 2)), "bilinear")
    mean = tuple(float(v) for v in cfg.get("image_mean", DEFAULT_MEAN[family]))
    std = tuple(float(v) for v in cfg.get("image_std", DEFAULT_STD[family]))
    if not cfg.get("do_normalize", True):
        mean, std = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
    rescale = float(cfg.get("rescale_factor", 1 / 255)) if cfg.get("do_rescale", True) else 1.0
    return Preprocess(size, shortest, crop, resample, rescale, mean, std), str(path)


class ImageModel:
    """An image model read from a local folder: ``features(pixels) -> [n, D]`` and, where it has a
    classification head, ``logits``."""

    def __init__(self, folder: str | os.PathLike, device: str | torch.device = "cpu"):
        self.folder = Path(folder)
        cfg_path = self.folder / "config.json"
        if not self.folder.is_dir():
            raise DataError(self.folder, "model folder not found (a folder with config.json and model.safetensors)")
        if not cfg_path.is_file():
            raise DataError(self.folder, "no config.json: not a transformers model folder")
        config = read_json(cfg_path)
        if not isinstance(config, dict):
            raise DataError(cfg_path, "expected a JSON object")
        if not any((self.folder / name).is_file() for name in WEIGHTS):
            pickled = [p.name for p in self.folder.glob("*.bin")] + [p.name for p in self.folder.glob("*.pt*")]
            hint = (
                f" ({', '.join(sorted(pickled))} is pickled and not loaded; save it as safetensors)" if pickled else ""
            )
            raise DataError(self.folder, f"no weights: put the model's model.safetensors beside its config.json{hint}")
        arch = (config.get("architectures") or [None])[0]
        if arch not in SUPPORTED:
            known = ", ".join(SUPPORTED)
            raise DataError(cfg_path, f"architecture {arch!r} is not supported (supported: {known})")
        import transformers
        from transformers.utils import logging as hf_logging

        cls = getattr(transformers, arch)
        bar = hf_logging.is_progress_bar_enabled()
        hf_logging.disable_progress_bar()  # its "Loading weights" bar is not ours to show
        try:
            self.model = cls.from_pretrained(self.folder, local_files_only=True, use_safetensors=True)
        except (OSError, ValueError, RuntimeError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise DataError(self.folder, f"cannot load the model: {first}") from None
        finally:
            if bar:
                hf_logging.enable_progress_bar()
        self.arch = arch
        self.family = SUPPORTED[arch]
        self.model.eval().to(device)
        self.device = torch.device(device)
        self.preprocess, self.preprocess_source = read_preprocess(self.folder, self.family, config)
        self.has_head = arch == "ViTForImageClassification"
        if arch == "CLIPVisionModelWithProjection":
            self.dim = int(self.model.config.projection_dim)
        else:
            self.dim = int(self.model.config.hidden_size)
        self.num_labels = int(self.model.config.num_labels) if self.has_head else 0

    def __call__(self, images: torch.Tensor, logits: bool = False) -> torch.Tensor:
        """``images`` ``[n, H, W, 3]`` RGB 0..255 -> ``[n, D]`` (``[n, D + labels]`` with ``logits``)."""
        return self.embed(self.preprocess(images.to(self.device)), logits)

    @torch.no_grad()
    def embed(self, pixels: torch.Tensor, logits: bool = False) -> torch.Tensor:
        """Preprocessed ``[n, 3, h, w]`` model input -> ``[n, D]`` (``[n, D + labels]`` with ``logits``)."""
        m = self.model
        if self.arch == "ViTForImageClassification":
            feats = m.vit(pixel_values=pixels).last_hidden_state[:, 0]
            return torch.cat([feats, m.classifier(feats)], dim=1) if logits else feats
        if self.arch == "ViTModel":
            return m(pixel_values=pixels).last_hidden_state[:, 0]
        if self.arch == "CLIPVisionModel":
            return m(pixel_values=pixels).pooler_output
        return m(pixel_values=pixels).image_embeds


@dataclass
class ExtractConfig:
    """``qad features extract``: the data root (its connectivity names the viewpoints and their poses), the
    skybox folder (``<scan>/matterport_skybox_images/`` or ``<scan>/``), the model folder and the output file."""

    data_root: Path
    skyboxes: Path
    model: Path
    out: Path
    objects: Path | None = None
    logits: bool = False
    batch_size: int = 36
    device: str = "cpu"
    camera: Camera = field(default_factory=Camera)
    face_size: int | None = 512
    scans: list[str] | None = None
    progress: bool = True
    force: bool = False


@dataclass
class ExtractResult:
    out: Path
    keys: int
    computed: int
    resumed: int
    width: int
    images_per_s: float
    seconds: float
    preprocess: str
    objects: int = 0


def _partial_dir(out: Path) -> Path:
    return out.with_name(out.name + ".partial")


def _save_npy(path: Path, arr: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def _viewpoints(cfg: ExtractConfig) -> list[tuple[str, str, np.ndarray]]:
    """(scan, viewpoint, pose rotation) of every included viewpoint of the chosen scans."""
    graphs = GraphStore(cfg.data_root, cache=None)
    scans = graphs.scans()
    if cfg.scans:
        unknown = [s for s in cfg.scans if s not in scans]
        if unknown:
            raise ConfigError(f"--scans: {', '.join(unknown)} not in {cfg.data_root / 'connectivity'}")
        scans = [s for s in scans if s in set(cfg.scans)]
    out = []
    for scan in scans:
        conn = Path(cfg.data_root) / "connectivity" / f"{scan}_connectivity.json"
        records = read_json(conn)
        poses = {str(r["image_id"]): r["pose"] for r in records if isinstance(r, dict) and r.get("included")}
        for vp in graphs[scan].viewpoints:
            out.append((scan, vp, pose_rotation(poses[vp])))
    return out


def _check_inputs(cfg: ExtractConfig, out: Path) -> BBoxIndex | None:
    """Refuse outputs that exist (without ``force``), a missing skybox folder or box set, a bad batch size;
    returns the REVERIE boxes when objects are asked for."""
    for path in (out, cfg.objects):
        if path is not None and Path(path).exists() and not cfg.force:
            raise ConfigError(f"{path} exists (--force rewrites it)")
    boxes = BBoxIndex(cfg.data_root) if cfg.objects is not None else None
    if boxes is not None and not boxes.has_boxes():
        raise DataError(cfg.data_root, "--objects: the root has no REVERIE boxes (REVERIE/BBox/ or BBoxes.json)")
    if not Path(cfg.skyboxes).is_dir():
        raise DataError(cfg.skyboxes, "skybox folder not found")
    if cfg.batch_size < 1:
        raise ConfigError("--batch-size must be >= 1")
    return boxes


def _open_partial(partial: Path, options: dict) -> set[str]:
    """The partial folder, made (or resumed when it was made with the same ``options``: another is a
    ConfigError) and stamped with ``options``; returns the keys already done there."""
    stamp = partial / "options.json"
    if partial.is_dir() and stamp.is_file():
        before = read_json(stamp)
        if before != options:
            diff = sorted(k for k in options if before.get(k) != options[k])
            raise ConfigError(
                f"{partial} holds a partial extraction made with other options ({', '.join(diff)}): "
                "run again with those, or remove the folder"
            )
    partial.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(stamp, json.dumps(options, indent=1).encode())
    return {p.stem for p in partial.glob("*.npy")}


def _extract_viewpoint(model, cfg: ExtractConfig, scan: str, vp: str, rot, width: int, boxes, partial: Path, bar):
    """Render one viewpoint's 36 views, embed them (and its objects) and write them into ``partial``."""
    key = feature_key(scan, vp)
    faces = load_skybox(cfg.skyboxes, scan, vp, face_size=cfg.face_size)
    views = render_36(faces, cfg.camera, rot, cfg.device, as_uint8=False)
    assert isinstance(views, torch.Tensor)
    views = views.round()  # the simulator's 8-bit frame
    chunks = []
    for k in range(0, NUM_VIEWS, cfg.batch_size):
        chunks.append(model(views[k : k + cfg.batch_size], logits=cfg.logits).float().cpu())
        bar.update(len(chunks[-1]))
    feats = torch.cat(chunks).numpy().astype(np.float32)
    if feats.shape != (NUM_VIEWS, width) or not np.isfinite(feats).all():
        raise DataError(cfg.model, f"model gave non-finite or mis-shaped features {list(feats.shape)}", key)
    if boxes is not None:  # written before the view file, which marks the key done
        objs = boxes.scan_objects(scan).get(vp, [])
        _save_objects(partial / f"{key}.objects.npz", *object_features(model, views, objs, cfg))
    _save_npy(partial / f"{key}.npy", feats)


def _write_views(out: Path, partial: Path, todo: list, width: int, attrs: dict) -> None:
    """The view feature file ``out`` from the partial folder's per-viewpoint arrays."""
    with _atomic_h5(out, attrs) as h5:
        for scan, vp, _ in todo:
            key = feature_key(scan, vp)
            arr = np.load(partial / f"{key}.npy", allow_pickle=False)
            if arr.shape != (NUM_VIEWS, width):
                raise DataError(partial / f"{key}.npy", f"has shape {list(arr.shape)}, expected [36, {width}]")
            h5.create_dataset(key, data=arr.astype(np.float32))


def _write_objects(path: Path, partial: Path, todo: list, attrs: dict) -> int:
    """The object feature file ``path`` from the partial folder's per-viewpoint records; returns the objects."""
    n_objects = 0
    with _atomic_h5(path, attrs) as h5:
        for scan, vp, _ in todo:
            key = feature_key(scan, vp)
            with np.load(partial / f"{key}.objects.npz", allow_pickle=False) as rec:
                if len(rec["feats"]) == 0:
                    continue  # the layout: a missing key means no objects
                ds = h5.create_dataset(key, data=rec["feats"].astype(np.float32))
                ds.attrs["directions"] = rec["directions"].astype(np.float32)
                ds.attrs["sizes"] = rec["sizes"].astype(np.float32)
                ds.attrs["obj_ids"] = np.asarray([str(i) for i in rec["obj_ids"]], dtype="S")
                n_objects += len(rec["feats"])
    return n_objects


def extract_features(cfg: ExtractConfig) -> ExtractResult:
    """Render, embed and write the view features of a data root (see the module docstring)."""
    from tqdm import tqdm

    out = Path(cfg.out)
    boxes = _check_inputs(cfg, out)
    model = ImageModel(cfg.model, cfg.device)
    if cfg.logits and not model.has_head:
        raise ConfigError(f"--logits: {cfg.model} ({model.arch}) has no classification head")
    width = model.dim + (model.num_labels if cfg.logits else 0)
    todo = _viewpoints(cfg)
    for scan, vp, _ in todo:  # every viewpoint's images are there before any work
        find_skybox(cfg.skyboxes, scan, vp)
    options = {
        "model": str(Path(cfg.model).resolve()),
        "arch": model.arch,
        "width": width,
        "logits": cfg.logits,
        "camera": asdict(cfg.camera),
        "face_size": cfg.face_size,
        "skyboxes": str(Path(cfg.skyboxes).resolve()),
        "objects": cfg.objects is not None,
    }
    partial = _partial_dir(out)
    done = _open_partial(partial, options)
    remaining = [t for t in todo if feature_key(t[0], t[1]) not in done]
    resumed = len(todo) - len(remaining)
    start = time.perf_counter()
    bar = tqdm(total=len(remaining) * NUM_VIEWS, desc="extracting", unit="img", disable=not cfg.progress)
    try:
        for scan, vp, rot in remaining:
            _extract_viewpoint(model, cfg, scan, vp, rot, width, boxes, partial, bar)
    except BaseException:
        if not any(partial.glob("*.npy")):  # nothing to resume from: leave nothing behind
            shutil.rmtree(partial, ignore_errors=True)
        raise
    finally:
        bar.close()
    seconds = time.perf_counter() - start
    attrs = {"qad_extract": json.dumps(options)}
    _write_views(out, partial, todo, width, attrs)
    n_objects = _write_objects(Path(cfg.objects), partial, todo, attrs) if cfg.objects is not None else 0
    shutil.rmtree(partial)
    rate = len(remaining) * NUM_VIEWS / seconds if remaining and seconds > 0 else 0.0
    return ExtractResult(
        out, len(todo), len(remaining), resumed, width, rate, seconds, model.preprocess_source, n_objects
    )


def crop_box(view: torch.Tensor, box: tuple[float, float, float, float], camera: Camera) -> torch.Tensor:
    """The pixels ``[h, w, 3]`` of a REVERIE box ``(x, y, w, h)`` (in a 640 x 480 view) in a rendered ``view``
    of ``camera``'s size: the box scaled to the camera, widened to whole pixels, at least one pixel."""
    sx, sy = camera.width / IMAGE_W, camera.height / IMAGE_H
    x, y, w, h = box
    x0 = min(max(int(np.floor(x * sx)), 0), camera.width - 1)
    y0 = min(max(int(np.floor(y * sy)), 0), camera.height - 1)
    x1 = min(max(int(np.ceil((x + w) * sx)), x0 + 1), camera.width)
    y1 = min(max(int(np.ceil((y + h) * sy)), y0 + 1), camera.height)
    return view[y0:y1, x0:x1]


def object_features(model: ImageModel, views: torch.Tensor, objs: list[ObjectBox], cfg: ExtractConfig):
    """(feats, directions, sizes, obj_ids) of a viewpoint's objects, in ``qad features build``'s row order, each
    the model's embedding of the crop of its largest box."""
    width = model.dim + (model.num_labels if cfg.logits else 0)
    layout = scan_object_features("", {"": objs}, {o.words: 0 for o in objs}, np.zeros((1, 0), np.float32))
    if "_" not in layout:
        return np.zeros((0, width), np.float32), np.zeros((0, 2)), np.zeros((0, 2)), []
    rec = layout["_"]
    by_id = {o.obj_id: o for o in objs}
    pixels = []
    for obj_id in rec.obj_ids:
        view, *box = max(by_id[obj_id].boxes, key=lambda b: b[3] * b[4])
        crop = crop_box(views[int(view)], (box[0], box[1], box[2], box[3]), cfg.camera)
        pixels.append(model.preprocess(crop.unsqueeze(0).to(model.device)))
    feats = []
    for k in range(0, len(pixels), cfg.batch_size):
        feats.append(model.embed(torch.cat(pixels[k : k + cfg.batch_size]), logits=cfg.logits).float().cpu())
    return torch.cat(feats).numpy(), rec.directions, rec.sizes, list(rec.obj_ids)


def _save_objects(path: Path, feats, directions, sizes, obj_ids) -> None:
    buf = io.BytesIO()
    ids = np.asarray([str(i) for i in obj_ids], dtype="U64") if obj_ids else np.zeros(0, dtype="U1")
    np.savez(buf, feats=feats, directions=directions, sizes=sizes, obj_ids=ids)
    atomic_write_bytes(path, buf.getvalue())
