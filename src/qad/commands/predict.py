"""``qad predict``: submission-format predictions of a trained run, greedy episodes through the inference engine
(``qad.agent.engine``) on the backend of ``--backend``."""

from __future__ import annotations

from ..errors import ConfigError
from .common import add_data_args, add_feature_args, device_name, positive_int, seed_int

BACKEND_CHOICES = ("torch", "torchscript", "onnxruntime", "eager")


def register(sub) -> None:
    q = sub.add_parser(
        "predict",
        help="write submission-format predictions of a trained run",
        description="Greedy rollouts of RUN_DIR/best (or last) on a split, in the submission format that `qad "
        "evaluate` scores, run by the inference engine (the map's tensors updated in place each step) on "
        "--backend: the same actions as the training loop's eager rollouts (INT8 aside).",
    )
    q.add_argument("--run", required=True, metavar="RUN_DIR")
    add_data_args(q, split="val_unseen", dataset=False)
    add_feature_args(q)
    q.add_argument("--out", required=True, metavar="FILE")
    q.add_argument(
        "--checkpoint",
        choices=("best", "last"),
        default=None,
        help="checkpoint folder inside the run (default best/, else last/)",
    )
    q.add_argument("--device", type=device_name, default="cpu", help="cpu or cuda (default cpu)")
    q.add_argument(
        "--sample",
        type=positive_int,
        default=None,
        metavar="N",
        help="only N episodes of the split, drawn at random with --seed (score them with "
        "`qad evaluate --only-present`)",
    )
    q.add_argument("--seed", type=seed_int, default=0, help="seed of --sample (default 0)")
    q.add_argument(
        "--backend",
        choices=BACKEND_CHOICES,
        default=None,  # torch; None tells a --backend torch typed beside --onnx from none typed
        help="torch: the checkpoint in PyTorch (default); torchscript: frozen traced graphs; onnxruntime: the "
        "checkpoint exported to ONNX (a temporary folder) in onnxruntime, CPU; eager: the training loop's "
        "rollouts (agent.rollout, the reference the others are held to)",
    )
    q.add_argument(
        "--int8",
        action="store_true",
        help="with --backend onnxruntime: dynamic INT8 quantisation of the export (scores not eager's)",
    )
    q.add_argument(
        "--onnx",
        default=None,
        metavar="EXPORT_DIR",
        help="drive the agent with an existing ONNX export of the run (`qad export onnx`, FP32 or --int8) in "
        "onnxruntime instead of the PyTorch checkpoint",
    )
    q.set_defaults(func=run_predict)


def backend_of(args) -> str:
    """The engine backend the flags name (``onnxruntime-int8`` for ``--backend onnxruntime --int8``)."""
    backend = args.backend or "torch"
    if args.onnx and args.int8:  # before: "give it with --backend onnxruntime", which --onnx refuses in turn
        raise ConfigError(
            "--onnx runs that export as it is: leave out --int8 (`qad export onnx --int8` writes the quantised copy "
            "as its own folder, EXPORT_int8: name that one)"
        )
    if args.int8 and backend != "onnxruntime":
        raise ConfigError(f"--int8 quantises the ONNX export: give it with --backend onnxruntime, not {backend}")
    if args.onnx and args.backend is not None:  # before, --backend torch beside --onnx ran the export, not torch
        raise ConfigError(f"--onnx runs that export as it is: leave out --backend {args.backend}")
    return "onnxruntime-int8" if args.int8 else backend


def run_predict(args) -> int:
    from ..train.rundir import check_not_run_input
    from ..train.runs import predict

    backend = backend_of(args)
    check_not_run_input(args.out, runs=[args.run], roots=[args.data_root])  # never over what it reads
    model = None
    if args.onnx:
        import sys

        import torch

        from ..export.onnx import OnnxNavigator
        from ..train.rundir import check_out_file
        from ..train.runs import checkpoint_dir

        check_out_file(args.out)  # before the export is read: a bad --out fails first, in one line
        model = OnnxNavigator(args.onnx, threads=torch.get_num_threads())
        note = model.check_source(checkpoint_dir(args.run, args.checkpoint))  # never another model's predictions
        if note:
            print(f"qad: note: {note}", file=sys.stderr, flush=True)
    summary, preds = predict(
        args.run,
        args.split,
        args.out,
        data_root=args.data_root,
        checkpoint=args.checkpoint,
        device=args.device,
        view_features=args.view_features,
        object_features=args.object_features,
        sample=args.sample,
        seed=args.seed,
        model=model,
        backend=backend,
    )
    line = f"wrote {len(preds)} predictions to {args.out}"
    if summary:
        line += f" (SR {summary['sr']:.2f} SPL {summary['spl']:.2f})"
    print(line)
    return 0
