"""The net under the model and the losses: one test per deliberate one-line bug that the rest of the suite let
pass, each against a value worked out independently of the code it checks.

The bugs (each must make its test fail): alpha and 1-alpha swapped in L_D; the fusion gate's sigma and 1-sigma
swapped; the NQG's local slots attending to the global tokens (or the global slots to the local ones); the IQA's
instruction cross-attention run before its self-attention; the expert's cost reduced to d(n, goal); the expert's
ties going to the last argmin.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from qad.env.expert import spl_expert_action
from qad.models import Navigator
from qad.train.config import TrainConfig
from qad.train.stages import distill_objective
from test_models import ragged_batch, tiny_config


# ---- L_D = alpha NTD + (1 - alpha) KL -----------------------------------------------------------------------
@pytest.mark.parametrize("alpha, expected", [(0.2, 0.2 * 1 + 0.8 * 3), (0.9, 0.9 * 1 + 0.1 * 3), (1.0, 1.0)])
def test_distillation_objective_weighs_ntd_by_alpha_and_kl_by_one_minus_alpha(alpha, expected):
    cfg = dataclasses.replace(TrainConfig(), distill_alpha=alpha)
    # two episodes whose NTD sums to 2 and KL to 6: per episode NTD 1, KL 3
    total, ntd, kl = distill_objective(cfg, torch.tensor([1.5, 0.5]), torch.tensor([2.0, 4.0]), episodes=2)
    assert float(ntd) == pytest.approx(1.0) and float(kl) == pytest.approx(3.0)
    assert float(total) == pytest.approx(expected)  # alpha 0.2: 2.6 (swapped: 0.8 + 0.6 = 1.4)


# ---- the fusion gate ------------------------------------------------------------------------------------------
def _gate_head(model: Navigator) -> torch.nn.Module:
    """The gate's ClsHead: ``[B, 2d] -> [B]``, sigma = sigmoid of it (wherever the model keeps it)."""
    return model.fusion.gate


@pytest.mark.parametrize("gate_logit", [30.0, -30.0])
def test_fusion_gate_weighs_the_global_branch_by_sigma_and_the_local_by_one_minus_sigma(tiny_bert, gate_logit):
    torch.manual_seed(0)
    model = Navigator(tiny_config(tiny_bert)).eval()
    last = _gate_head(model).net[-1]
    with torch.no_grad():  # sigma = sigmoid(+-30): 1 or 0 up to 1e-13, whatever the tokens
        last.weight.zero_()
        last.bias.fill_(gate_logit)
    (txt_ids, txt_mask), pano, nav_inputs = ragged_batch(model)
    out = model.navigate(nav_inputs(model.encode_text(txt_ids, txt_mask), model.encode_panorama(**pano)))
    local = out.local_logits[out.local_mask]
    glob = out.global_logits[out.fused_mask]
    if gate_logit > 0:  # sigma = 1: the local scores vanish, the global ones stand
        assert local.abs().max() < 1e-6 and glob.abs().max() > 1e-3
    else:
        assert glob.abs().max() < 1e-6 and local.abs().max() > 1e-3


# ---- the NQG: each branch's slots read their own branch only ------------------------------------------------
def test_nqg_local_slots_read_only_local_tokens_and_global_slots_only_global_tokens(tiny_bert):
    torch.manual_seed(0)
    model = Navigator(tiny_config(tiny_bert, slot_dist_bias=False)).eval()
    (txt_ids, txt_mask), pano, nav_inputs = ragged_batch(model)
    txt, views = model.encode_text(txt_ids, txt_mask), model.encode_panorama(**pano)
    base = model.navigate(nav_inputs(txt, views))

    x = nav_inputs(txt, views)
    x.gmap_embeds = x.gmap_embeds + torch.randn_like(x.gmap_embeds)  # other map nodes
    other_map = model.navigate(x)
    assert torch.allclose(other_map.q_local, base.q_local, atol=1e-6)
    assert (other_map.q_global - base.q_global).abs().max() > 1e-3

    other_views = model.navigate(nav_inputs(txt, views + torch.randn_like(views)))  # another panorama
    assert torch.allclose(other_views.q_global, base.q_global, atol=1e-6)
    assert (other_views.q_local - base.q_local).abs().max() > 1e-3


# ---- the IQA: self-attention over the queries, then the instruction ------------------------------------------
def test_iqa_runs_self_attention_then_instruction_cross_attention(tiny_bert):
    """Eq. 3-5 with one aligner layer, composed here from the aligner's two blocks in the paper's order."""
    torch.manual_seed(0)
    model = Navigator(tiny_config(tiny_bert, iqa_layers=1, state_norm=False)).eval()
    (txt_ids, txt_mask), pano, nav_inputs = ragged_batch(model)
    x = nav_inputs(model.encode_text(txt_ids, txt_mask), model.encode_panorama(**pano))
    out = model.navigate(x)
    slots = torch.cat([out.q_local, out.q_global], dim=1)
    txt_bias = (~x.txt_mask).float()[:, None, None, :] * -1e4
    aligner = model.interaction.aligner
    self_block, text_block = aligner.self_layers[0], aligner.text_layers[0]
    with torch.no_grad():  # weights far from their small init, so that the two orders differ clearly
        for param in aligner.parameters():
            param.normal_(0, 0.3)
        out = model.navigate(x)
        h = self_block(slots)[0]
        paper_order = text_block(h, txt_bias, x.txt_embeds)[0]
        swapped = self_block(text_block(slots, txt_bias, x.txt_embeds)[0])[0]
    assert (paper_order - swapped).abs().max() > 1e-3  # the two orders are told apart
    assert torch.allclose(out.state, paper_order, atol=1e-5)


# ---- the expert: DUET's cost d(cur, n) + d(n, goal), first minimum on ties ----------------------------------
def test_expert_minimises_distance_to_the_node_plus_distance_on_to_the_goal(make_graph):
    from qad.data.annotations import Episode

    # on a line: cur 0, y 2, goal 6, x 6.5 (joined to cur directly): x is nearest the goal (0.5 m against 4 m),
    # but y's route is shorter: cost x = 6.5 + 0.5 = 7, cost y = 2 + 4 = 6
    nodes = {"cur": (0, 0), "y": (2, 0), "g": (6, 0), "x": (6.5, 0)}
    graph = make_graph(nodes, [("cur", "x"), ("x", "g"), ("cur", "y"), ("y", "g")])
    d = graph.dist
    cur, x, y, g = (graph.index[v] for v in ("cur", "x", "y", "g"))
    assert (d[cur, x], d[x, g], d[cur, y], d[y, g]) == pytest.approx((6.5, 0.5, 2, 4))
    episode = Episode(instr_id="e_0", dataset="r2r", scan="toy", path=["cur", "g"], heading=0.0, instruction="go")
    assert spl_expert_action(graph, episode, cur, [x, y]) == y
    assert spl_expert_action(graph, episode, cur, [y, x]) == y


def test_expert_ties_go_to_the_first_frontier_node(make_graph):
    from qad.data.annotations import Episode

    nodes = {"cur": (0, 0), "p": (3, 0), "q": (-3, 0), "g": (0, 4)}
    graph = make_graph(nodes, [("cur", "p"), ("cur", "q"), ("p", "g"), ("q", "g")])
    cur, p, q = (graph.index[v] for v in ("cur", "p", "q"))
    episode = Episode(instr_id="e_0", dataset="r2r", scan="toy", path=["cur", "g"], heading=0.0, instruction="go")
    cost = graph.dist[cur, [p, q]] + graph.dist[[p, q], graph.index["g"]]
    assert cost[0] == cost[1] and np.isfinite(cost).all()  # 3 + 5 both ways
    assert spl_expert_action(graph, episode, cur, [p, q]) == p
    assert spl_expert_action(graph, episode, cur, [q, p]) == q


# ---- checkpoints of the layout before the parts were modules --------------------------------------------------
def test_resume_refuses_optimizer_moments_of_the_old_parameter_order(tiny_root, tmp_path, capsys):
    import json

    from qad.cli import main
    from test_faults import _tiny_config_files

    model_cfg, train_cfg = _tiny_config_files(tmp_path, checkpoint_every=2)
    run = tmp_path / "run"
    args = ["train", "--data-root", tiny_root, "--config", model_cfg, "--train-config", train_cfg, "--iters", 4,
            "--no-progress", "--out", run]
    assert main([str(a) for a in args]) == 0
    state_file = run / "last" / "trainer_state.json"
    state = json.loads(state_file.read_text())
    assert state["param_layout"] == 2
    del state["param_layout"]  # as qad wrote it before
    state_file.write_text(json.dumps(state))
    capsys.readouterr()
    assert main(["train", "--resume", "--out", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "older qad" in err[0] and "--init" in err[0], err
    assert Navigator.from_pretrained(run).config.hidden_size == 32  # its weights still load
