"""``qad models``: the model presets (``--config``) with their sizes, and the training recipes (``--train-config``)."""

from __future__ import annotations

import json


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "models",
        help="list the model presets (with sizes) and the training recipes",
        description="The model presets that --config names (qad.models.config.PRESETS), "
        "with their widths, depths, query slots and parameter counts (random weights, counted "
        "without allocating them), and the training recipes that --train-config names "
        "(qad.train.config.TRAIN_PRESETS). A --config may also be a model config JSON file.",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def preset_rows() -> list[dict]:
    """One row per preset: its architecture numbers and parameter counts (total and without the word table)."""
    import torch

    from ..eval.efficiency import parameter_counts
    from ..models import Navigator, get_config, list_presets

    rows = []
    for name in list_presets():
        cfg = get_config(name)
        with torch.device("meta"):  # shapes only: no memory, no pretrained weights read
            counts = parameter_counts(Navigator(cfg.replace(text_init=False)))
        depths = (
            f"{cfg.text_layers}/{cfg.pano_layers}/{cfg.cross_layers}"
            if cfg.interaction == "dense"
            else f"{cfg.text_layers}/{cfg.pano_layers}/{cfg.nqg_layers}/{cfg.iqa_layers}"
        )
        rows.append(
            {
                "preset": name,
                "interaction": cfg.interaction,
                "hidden_size": cfg.hidden_size,
                "num_heads": cfg.num_heads,
                "depths": depths,
                "queries": "-" if cfg.interaction == "dense" else f"{cfg.num_local_queries}/{cfg.num_global_queries}",
                "params": counts["params"],
                "params_no_embed": counts["params_no_embed"],
            }
        )
    return rows


def run(args) -> int:
    from ..train.config import TRAIN_PRESETS

    rows = preset_rows()
    if args.json:
        print(json.dumps({"presets": rows, "train_presets": TRAIN_PRESETS}))
        return 0
    print(
        "model presets (--config NAME); depths text/panorama/NQG/IQA (dense: text/panorama/cross), "
        "queries K_L/K_G, params in millions (without the word table in brackets):"
    )
    for r in rows:
        print(
            f"  {r['preset']:15s} {r['interaction']:6s} width {r['hidden_size']:4d} heads {r['num_heads']:2d}  "
            f"depths {r['depths']:8s} queries {r['queries']:6s} {r['params'] / 1e6:6.1f} M "
            f"({r['params_no_embed'] / 1e6:.1f} M)"
        )
    print("training recipes (--train-config NAME; a JSON file of TrainConfig fields also works):")
    for name, options in TRAIN_PRESETS.items():
        print(f"  {name:15s} " + ", ".join(f"{k}={json.dumps(v)}" for k, v in options.items()))
    return 0
