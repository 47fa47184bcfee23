"""``qad export onnx``: a run's checkpoint as ONNX graphs (text, panorama, navigate) plus a JSON sidecar."""

from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError
from .common import int_at_least


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "export",
        help="export a trained navigator for deployment (onnx)",
        description="Export a navigator; see `qad export onnx --help`.",
    )
    sub = parser.add_subparsers(dest="format", metavar="FORMAT", parser_class=type(parser))
    p = sub.add_parser(
        "onnx",
        help="a run's checkpoint as ONNX graphs for onnxruntime",
        description="Write RUN's checkpoint (best/, else last/) as a folder OUT of three ONNX graphs with "
        "dynamic batch, word, view and node axes: text.onnx (encode_text, once per episode), panorama.onnx "
        "(encode_panorama) and navigate.onnx (navigate; the map update between the two runs on the agent "
        "side), and onnx_export.json (config, input/output names, opset). Load it with "
        "qad.export.onnx.OnnxNavigator(OUT), which qad.agent.rollout drives like a Navigator.",
    )
    p.add_argument(
        "--run",
        required=True,
        metavar="RUN_DIR",
        help="run folder (best/ or last/ with model.safetensors) or a checkpoint folder",
    )
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="output folder (created; an existing one must be empty or a previous export)",
    )
    p.add_argument(
        "--checkpoint",
        choices=("best", "last"),
        default=None,
        help="which checkpoint (default best/, else last/); a named one must exist",
    )
    p.add_argument("--opset", type=int_at_least(16), default=None, help="ONNX opset (default 17; at least 16)")
    p.add_argument(
        "--int8",
        action="store_true",
        help="also write a dynamically INT8-quantised copy to DIR_int8 (onnxruntime quantize_dynamic)",
    )
    p.set_defaults(func=handler)
    parser.set_defaults(func=lambda args: parser.print_help() or 2)


def handler(args) -> int:
    import onnx  # noqa: F401  (the [export] extra: missing, it is one line naming it, before any work)
    import onnxruntime  # noqa: F401

    from ..export.onnx import OPSET, default_int8_dir, export_onnx, quantize_int8
    from ..paths import file_sha256
    from ..train.rundir import check_out_place
    from ..train.runs import checkpoint_dir, load_run_model

    run = Path(args.run)
    if not run.is_dir():
        raise ConfigError(f"--run {run}: not a directory")
    check_out_place(args.out)  # before the model is loaded: a file or an unwritable place fails first, in one line
    top = _max_opset()
    if args.opset is not None and top is not None and args.opset > top:  # before, a RuntimeError traceback
        import torch

        raise ConfigError(f"--opset {args.opset}: torch {torch.__version__} exports opsets 16 to {top}")
    if args.int8:
        check_out_place(default_int8_dir(Path(args.out)), flag="--int8's folder")
    source = checkpoint_dir(run, args.checkpoint)
    model = load_run_model(run, args.checkpoint)
    digest = file_sha256(source / "model.safetensors")  # what `qad predict --onnx` checks the export against
    out = export_onnx(model, args.out, opset=args.opset or OPSET, source=str(source), source_sha256=digest)
    print(f"exported {source} to {out} (text.onnx, panorama.onnx, navigate.onnx, onnx_export.json)")
    if args.int8:
        print(f"quantised to {quantize_int8(out)}")
    return 0


def _max_opset() -> int | None:
    """The highest opset ``torch.onnx.export(dynamo=False)`` writes (None where this torch does not say)."""
    try:
        from torch.onnx import _constants
    except ImportError:
        return None
    top = getattr(_constants, "ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET", None)
    return top if isinstance(top, int) else None
