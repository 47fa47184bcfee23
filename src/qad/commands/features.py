"""``qad features build``: object-observation view and object features of a data root (docs/features.md)."""

from __future__ import annotations

import time

from .common import add_data_args, positive_int, resolve_data_root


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
        type=positive_int,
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
    p.set_defaults(func=lambda args: p.print_help() or 2)


def build_handler(args) -> int:
    from ..data.feature_builder import build_features, feature_paths

    root = resolve_data_root(args.data_root)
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
