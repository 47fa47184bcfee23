"""``qad features build``: object-observation view and object features of a data root (docs/features.md);
``qad features extract``: view features rendered from skybox images through an image model (docs/rendering.md)."""

from __future__ import annotations

import time
from pathlib import Path

from ..errors import ConfigError
from .common import add_data_args, device_name, int_between, positive_int, resolve_data_root

MAX_WIDTH = 16384  # a feature width: wider than any image model's (1768 with DUET's logits); 10**9 asked for TiBs


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "features",
        help="build the per-view observation features of a data root",
        description="Feature files of a data root (see docs/features.md).",
    )
    actions = p.add_subparsers(dest="features_action", metavar="ACTION", parser_class=type(p))
    b = actions.add_parser(
        "build",
        help="build views.h5 and objects.h5 from REVERIE boxes (no-op when up to date)",
        description="Turn the REVERIE object boxes and the graph geometry into [36, D] view "
        "features and REVERIE-layout object features. These stand in for image features.",
    )
    add_data_args(b, split=None, dataset=False)
    b.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help="output folder (default: the data root's folder in qad's cache, used by every command)",
    )
    b.add_argument(
        "--encoder",
        metavar="PATH",
        default=None,
        help="local BERT-style folder for the name embeddings (default: packaged MiniLM-L6)",
    )
    b.add_argument(
        "--dim",
        type=int_between(1, MAX_WIDTH),
        metavar="D",
        default=None,
        help="feature width D via a fixed random orthogonal projection (default 2 x encoder width)",
    )
    b.add_argument("--force", action="store_true", help="rebuild even when the files are up to date")
    b.add_argument(
        "--skip-bad",
        action="store_true",
        help="skip bad BBox records and report how many (default: stop at the first one)",
    )
    b.set_defaults(func=build_handler)
    add_extract_parser(actions)
    p.set_defaults(func=lambda args: p.print_help() or 2)


def build_handler(args) -> int:
    from ..data.feature_builder import build_features, feature_paths

    root = resolve_data_root(args.data_root)
    if args.out is not None:  # never among what it reads: the root's graphs and boxes, the encoder
        from ..train.rundir import check_folder_not_input, check_out_kind, check_out_place

        if Path(args.out).exists() and not Path(args.out).is_dir():
            raise ConfigError(f"--out {args.out}: is a file, not a folder (the views.h5 and objects.h5 go in it)")
        if Path(args.out).resolve() == root.resolve():
            raise ConfigError(f"--out {args.out}: is the data root it reads; choose another folder")
        check_folder_not_input(args.out, inputs=[root / "connectivity", root / "REVERIE", args.encoder])
        check_out_kind(args.out, "features", layout=lambda name: True)  # not into a run, a demo, an export
        check_out_place(args.out)  # under a file, a name too long, not writable: one line before any work
    start = time.perf_counter()
    paths = build_features(
        root, out_dir=args.out, encoder=args.encoder, dim=args.dim, force=args.force, strict=not args.skip_bad
    )
    state = f"built in {time.perf_counter() - start:.1f} s" if paths.built else "up to date"
    print(f"features of {root}: {state}")
    print(f"views:   {paths.views}")
    print(f"objects: {paths.objects}")
    if paths.skipped:
        print(f"skipped {paths.skipped} bad BBox records")
    used = feature_paths(root)
    for kind, path in (("views", used.views), ("objects", used.objects)):
        if args.out is None and path != getattr(paths, kind):
            print(f"note: commands use the user-supplied {path} for {kind}")
    return 0


def add_extract_parser(actions) -> None:
    e = actions.add_parser(
        "extract",
        help="render the 36 views of each viewpoint from its skybox images and embed them with an image model",
        description="Render the 36 discretized views of every included viewpoint of a data root from its skybox "
        "images, as the Matterport3D Simulator renders them, run a local image model over them and write a "
        "DUET-layout HDF5 file of [36, D] float32 per <scan>_<viewpoint> (docs/rendering.md). Resumable: run "
        "the same command again after a kill.",
    )
    add_data_args(e, split=None, dataset=False)
    e.add_argument(
        "--skyboxes",
        metavar="DIR",
        required=True,
        help="skybox images: <DIR>/<scan>/matterport_skybox_images/<viewpoint>_skybox<i>_sami.jpg (or "
        "<viewpoint>_skybox_small.jpg, the simulator's strip; <DIR>/<scan>/ directly also works)",
    )
    e.add_argument(
        "--model",
        metavar="DIR",
        required=True,
        help="local transformers folder (config.json + model.safetensors): ViTModel, ViTForImageClassification, "
        "CLIPVisionModel or CLIPVisionModelWithProjection; nothing is downloaded",
    )
    e.add_argument("--out", metavar="FILE", required=True, help="output HDF5 file (e.g. views_vit.hdf5)")
    e.add_argument(
        "--objects",
        metavar="FILE",
        default=None,
        help="also write object features: each REVERIE box cropped from its rendered view, through the same "
        "model, in the REVERIE/DUET object layout (needs the root's REVERIE boxes)",
    )
    e.add_argument("--logits", action="store_true", help="append the classification logits (DUET's 768 + 1000 layout)")
    e.add_argument("--batch-size", type=positive_int, default=36, metavar="N", help="images per forward (36)")
    e.add_argument(
        "--device", type=device_name, default="cpu", help="cpu or cuda (default cpu): rendering and the model"
    )
    e.add_argument("--width", type=positive_int, default=640, help="view width in pixels (DUET's 640)")
    e.add_argument("--height", type=positive_int, default=480, help="view height in pixels (DUET's 480)")
    e.add_argument("--vfov", type=float, default=60.0, help="vertical field of view in degrees (DUET's 60)")
    e.add_argument(
        "--face-size",
        type=positive_int,
        default=512,
        help="area-downsize larger skybox faces to this size first, as the simulator's images were (512)",
    )
    e.add_argument("--scans", nargs="+", metavar="SCAN", default=None, help="only these scans (default all)")
    e.add_argument("--force", action="store_true", help="rewrite --out if it exists")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.set_defaults(func=extract_handler)


def extract_handler(args) -> int:
    import math

    from ..data.extract import ExtractConfig, extract_features
    from ..data.render import Camera

    if not 0 < args.vfov < 180:
        raise ConfigError(f"--vfov {args.vfov}: must be between 0 and 180 degrees")
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ConfigError(f"--device {args.device}: no CUDA device here")
    root = resolve_data_root(args.data_root)
    from ..train.rundir import check_not_input, check_out_file

    reads = [args.skyboxes, args.model, root / "connectivity", root / "REVERIE"]
    outputs = [("--out", args.out), ("--objects", args.objects)]
    for flag, out in outputs:  # before any work: never over what it reads, nor both outputs one file
        if out is not None:
            check_not_input(out, inputs=[o for f, o in outputs if f != flag], roots=reads, flag=flag)
            check_out_file(out, flag)
    cfg = ExtractConfig(
        data_root=root,
        skyboxes=Path(args.skyboxes),
        model=Path(args.model),
        out=Path(args.out),
        objects=None if args.objects is None else Path(args.objects),
        logits=args.logits,
        batch_size=args.batch_size,
        device=args.device,
        camera=Camera(args.width, args.height, math.radians(args.vfov)),
        face_size=args.face_size,
        scans=args.scans,
        progress=not args.no_progress,
        force=args.force,
    )
    res = extract_features(cfg)
    print(f"view features of {res.keys} viewpoints [36, {res.width}] -> {res.out}")
    if args.objects is not None:
        print(f"object features of {res.objects} boxed objects -> {args.objects}")
    if res.resumed:
        print(f"resumed: {res.resumed} viewpoints were done by an earlier run, {res.computed} computed now")
    if res.computed:
        print(f"{res.computed * 36} images in {res.seconds:.1f} s ({res.images_per_s:.1f} images/s on {args.device})")
    print(f"preprocessing: {res.preprocess}")
    return 0
