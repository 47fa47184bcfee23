"""One decision step of the official DUET navigation model beside qad's shipped demo models, timed in one process.

Usage: python research/duet_step_speed.py --duet /work/.mirror/cshizhe+VLN-DUET/repo [--rounds 30] [--warmup 5]
[--out duet_step.json]   (--duet: a bare git mirror of github.com/cshizhe/VLN-DUET)

What is timed, in strict alternation round by round (DUET, demo-student, demo-teacher, then the next round), one
step each per round, after --warmup untimed rounds: one decision step at batch 1, FP32, one thread
(``torch.set_num_threads(1)``), CPU time of the calling thread (``time.thread_time``, as ``qad bench efficiency
--threads 1 --clock cpu``), under the paper's protocol (docs/results-efficiency.md): one step = panorama encoding +
navigation, the instruction (44 tokens) encoded once outside the timed step, 36 panorama views (3 candidates + 33
other views), 6 visited nodes (map: [STOP] + 6 visited + 3 frontier nodes, the frontier the candidates). Every
model reads the same random inputs, qad's own ``qad.models.protocol.make_protocol_inputs`` (seed 0).

- DUET: ``GlocalTextPathNavCMT`` of ``map_nav_src/models/vilmodel.py`` with the R2R fine-tuning settings of
  ``scripts/run_r2r.sh`` (text 9 layers, cross-modal 4, panorama 2, hidden 768, ViT features 768 wide, angle
  features 4, ``graph_sprels``, dynamic fusion, no objects; bert-base-uncased's BertConfig), random weights (seed
  0). Its code is imported at run time from ``map_nav_src`` unpacked out of the mirror's HEAD into a temporary
  folder (``tools/duet_env_check.py``'s ``duet_source``); none of it is copied into qad. The step is DUET's
  ``forward('panorama')``, then what its agent does between the two calls on tensors already on the device
  (``r2r/agent.py`` ``_nav_vp_variable``: the [STOP] token prepended, the view and navigable masks), then
  ``forward('navigation')`` (its fusion loop in Python included). The numpy-side inputs its agent builds from the
  graph (position features, pairwise distances, node ids) are given, as qad's protocol gives them.
- qad: ``demo-student`` and ``demo-teacher`` loaded from ``src/qad/demo_weights`` (checked by sha256, as ``qad bench
  rollout`` loads them), stepped by ``qad.eval.efficiency.DecisionStep`` (``encode_panorama`` + ``navigate``, what
  ``qad bench efficiency`` times).

Stubs: none of DUET's imports is missing here (apex is absent; DUET falls back to ``torch.nn.LayerNorm`` itself).
One compatibility shim: DUET's ``__init__`` ends with ``self.init_weights()``, written for transformers 4; under
transformers 5 that fails (``all_tied_weights_keys`` is set by ``post_init``), so a subclass routes its first
``init_weights`` call through ``post_init`` (which initialises the weights as BERT does and calls ``init_weights``).
Nothing else of DUET is changed.

Params are every parameter (DUET's 30522 x 768 word table and qad's MiniLM included); "w/o word emb." drops the
word-embedding table. The x DUET column is DUET's median (min) time over the model's: how many times faster.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import torch

from qad.commands.common import nonnegative_int, positive_int

ROOT = Path(__file__).resolve().parents[1]
DUET = "DUET (official code)"

# scripts/run_r2r.sh (fine-tuning) and models/vlnbert_init.py get_vlnbert_models
DUET_SETTINGS = {
    "max_action_steps": 100,
    "image_feat_size": 768,
    "angle_feat_size": 4,
    "obj_feat_size": 0,
    "obj_loc_size": 3,
    "num_l_layers": 9,
    "num_pano_layers": 2,
    "num_x_layers": 4,
    "graph_sprels": True,
    "glocal_fuse": True,  # --fusion dynamic
    "fix_lang_embedding": False,
    "fix_pano_embedding": False,
    "fix_local_branch": False,
    "update_lang_bert": True,
    "output_attentions": True,
    "pred_head_dropout_prob": 0.1,
    "use_lang2visn_attn": False,
}


def _mirror_commit(mirror: str) -> str:
    return subprocess.run(
        ["git", "--git-dir", mirror, "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()


def duet_model(src: Path):
    """DUET's GlocalTextPathNavCMT (R2R settings, random weights, eval mode), imported from ``src`` (map_nav_src)."""
    sys.path.insert(0, str(src))
    from models.vilmodel import GlocalTextPathNavCMT
    from transformers import BertConfig

    class Duet(GlocalTextPathNavCMT):
        def init_weights(self):  # transformers 5: the first call goes through post_init (see the docstring)
            if self.__dict__.get("_post_init_done"):
                return super().init_weights()
            self._post_init_done = True
            self.post_init()

    config = BertConfig()  # bert-base-uncased: 768 wide, 12 heads, FFN 3072, vocabulary 30522, 2 token types
    for key, value in DUET_SETTINGS.items():
        setattr(config, key, value)
    torch.manual_seed(0)
    return Duet(config).eval()


def duet_step(model):
    """A no-argument callable running DUET's step on the protocol inputs; its text is encoded here, once."""
    from models.ops import gen_seq_masks

    x = _protocol_inputs(SimpleNamespace(hidden_size=model.config.hidden_size, feat_dim=768))
    batch, n_views = x.nav_types.shape
    n_nodes = x.gmap_mask.shape[1]
    with torch.no_grad():
        txt_embeds = model("language", {"txt_ids": x.txt_ids, "txt_masks": x.txt_mask})
    node_ids = [None] + [f"node{j}" for j in range(1, n_nodes)]
    cand_ids = [[None] + [node_ids[j] for j in x.cand_gmap_idx[b][x.nav_types[b] == 1].tolist()] for b in range(batch)]
    view_lens = torch.full((batch,), n_views, dtype=torch.long)
    stop_pos = torch.zeros(batch, 1, x.local_pos.shape[2])
    stop_pos[..., :7] = x.local_pos[:, :1, :7]  # the [STOP] row: the start node's position only (agent.py)
    gmap_img_embeds = x.gmap_embeds.clone()
    gmap_img_embeds[:, 0] = 0  # the [STOP] node's embedding is zero in DUET's agent
    pano_batch = {
        "view_img_fts": x.view_feats,
        "obj_img_fts": None,
        "loc_fts": x.view_loc,
        "nav_types": x.nav_types,
        "view_lens": view_lens,
        "obj_lens": None,
    }
    nav_batch = {
        "txt_embeds": txt_embeds,
        "txt_masks": x.txt_mask,
        "gmap_img_embeds": gmap_img_embeds,
        "gmap_step_ids": x.gmap_step_ids,
        "gmap_pos_fts": x.gmap_pos,
        "gmap_masks": x.gmap_mask,
        "gmap_pair_dists": x.gmap_dists,
        "gmap_visited_masks": x.gmap_visited,
        "gmap_vpids": [node_ids] * batch,
        "vp_pos_fts": torch.cat([stop_pos, x.local_pos], 1),
        "vp_obj_masks": None,
        "vp_cand_vpids": cand_ids,
    }

    def step():
        pano_embeds, _ = model("panorama", pano_batch)
        return model(
            "navigation",
            {
                **nav_batch,
                "vp_img_embeds": torch.cat([torch.zeros_like(pano_embeds[:, :1]), pano_embeds], 1),
                "vp_masks": gen_seq_masks(view_lens + 1),
                "vp_nav_masks": torch.cat([torch.ones(batch, 1).bool(), x.nav_types == 1], 1),
            },
        )["fused_logits"]

    return step


def qad_step(model):
    """A no-argument callable running qad's benchmark step (``DecisionStep``); its text is encoded here, once."""
    from qad.eval.efficiency import DecisionStep

    x = _protocol_inputs(model.config)
    with torch.no_grad():
        txt_embeds = model.encode_text(x.txt_ids, x.txt_mask)
    decision = DecisionStep(model, x)
    return lambda: decision(txt_embeds, x.view_feats)


def _protocol_inputs(config):
    from qad.models.protocol import make_protocol_inputs

    return make_protocol_inputs(config, 1)  # 44 tokens, 3 candidates, 6 visited nodes, seed 0


def time_rounds(steps: dict, rounds: int, warmup: int) -> dict[str, list[float]]:
    """``{name: [ms, ...]}``: ``warmup`` untimed rounds, then ``rounds`` rounds of one timed step per model, the
    models in strict alternation."""
    times: dict[str, list[float]] = {name: [] for name in steps}
    with torch.no_grad():
        for _ in range(warmup):
            for step in steps.values():
                step()
        for _ in range(rounds):
            for name, step in steps.items():
                start = time.thread_time()
                step()
                times[name].append(1000.0 * (time.thread_time() - start))
    return times


def markdown(rows: dict, reference: str) -> str:
    ref = rows[reference]
    lines = [
        "| model | Params (M) | w/o word emb. (M) | ms/step min | ms/step median | steps/s (median) "
        "| x DUET: median (min) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {r['params'] / 1e6:.2f} | {r['params_no_embed'] / 1e6:.2f} | {r['ms_min']:.2f} "
            f"| {r['ms_median']:.2f} | {r['steps_per_s']:.1f} | {ref['ms_median'] / r['ms_median']:.2f} "
            f"({ref['ms_min'] / r['ms_min']:.2f}) |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duet", required=True, metavar="MIRROR", help="bare git mirror of cshizhe/VLN-DUET")
    parser.add_argument("--rounds", type=positive_int, default=30, help="timed rounds (default 30)")
    parser.add_argument("--warmup", type=nonnegative_int, default=5, help="untimed rounds first (default 5)")
    parser.add_argument("--out", metavar="JSON", default=None, help="also write the results (and every time) as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    import transformers

    from qad import shipped
    from qad.eval.efficiency import parameter_counts
    from qad.train.runs import load_run_model

    sys.path.insert(0, str(ROOT / "tools"))
    from duet_env_check import duet_source

    try:
        commit = _mirror_commit(args.duet)
    except (subprocess.CalledProcessError, OSError) as exc:
        parser.error(f"--duet {args.duet}: not a git mirror ({exc})")
    shipped.check()
    qad_models = {
        "demo-student": load_run_model(shipped.SHIPPED / "student"),
        "demo-teacher": load_run_model(shipped.SHIPPED / "teacher"),
    }
    with tempfile.TemporaryDirectory(prefix="qad-duet-") as tmp:  # DUET's code lives here for the whole run
        duet = duet_model(duet_source(args.duet, Path(tmp)))
        rows = {DUET: {"params": sum(p.numel() for p in duet.parameters())}}
        rows[DUET]["params_no_embed"] = rows[DUET]["params"] - duet.embeddings.word_embeddings.weight.numel()
        rows.update({name: parameter_counts(model) for name, model in qad_models.items()})
        steps = {DUET: duet_step(duet)}
        steps.update({name: qad_step(model) for name, model in qad_models.items()})
        times = time_rounds(steps, args.rounds, args.warmup)
    for name, t in times.items():
        median = statistics.median(t)
        rows[name].update(ms_min=min(t), ms_median=median, steps_per_s=1000.0 / median, ms=t)
    print(
        f"One decision step, batch 1, FP32, 1 thread, CPU time of the thread; {args.rounds} rounds after "
        f"{args.warmup} warm-up rounds, strict alternation; DUET {commit[:12]}, torch {torch.__version__}.\n"
    )
    print(markdown(rows, DUET))
    if args.out:
        from qad.paths import atomic_write_text

        result = {
            "protocol": {
                "step": "panorama encoding + navigation (instruction of 44 tokens encoded once, excluded)",
                "panorama_views": 36,
                "n_candidates": 3,
                "n_visited": 6,
                "batch": 1,
                "dtype": "float32",
                "threads": 1,
                "clock": "time.thread_time",
                "rounds": args.rounds,
                "warmup": args.warmup,
                "order": list(steps),
                "duet_commit": commit,
                "duet_settings": DUET_SETTINGS,
                "torch": torch.__version__,
                "transformers": transformers.__version__,
                "machine": shipped.machine(),
                "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            },
            "models": rows,
        }
        atomic_write_text(Path(args.out), json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
