"""Paper mode (issue 28): the formulas as the paper writes them, its recipes, two teachers, a text encoder by
folder, feature augmentation, the training benchmark and the device check (its CPU dry run; the CUDA-marked
tests skip without a GPU)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from qad.cli import main as qad_main
from qad.data.augment import FeatureMix
from qad.data.feature_builder import resolve_features
from qad.data.features import FeatureStore
from qad.models import Navigator, NavigatorConfig, get_config
from qad.models.config import PAPER_SWITCHES, PRESETS
from qad.models.layers import Block
from qad.models.protocol import make_protocol_inputs
from qad.train.config import TRAIN_PRESETS, TrainConfig
from qad.train.distill import distillation_terms, ntd_loss, policy_kl
from qad.train.stages import distill_objective

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (make device-check)")

# a navigator small enough for CPU tests, in paper mode
TINY = dict(hidden_size=32, num_heads=2, text_layers=1, pano_layers=1, nqg_layers=1, iqa_layers=1,
            num_local_queries=4, num_global_queries=4, dropout=0.0, feat_dropout=0.0)


def tiny_config(tmp_path: Path, name: str = "tiny.json", **changes) -> str:
    path = tmp_path / name
    path.write_text(json.dumps({**TINY, **PAPER_SWITCHES, **changes}))
    return str(path)


def train_args(root, out, config, iters=2, *extra):
    return ["train", "--data-root", str(root), "--config", config, "--iters", str(iters), "--batch-size", "2",
            "--val-every", "0", "--val-max-episodes", "1", "--no-progress", "--out", str(out), *extra]


# ---- NTD and L_D as the paper writes them --------------------------------------------------------------------

def test_unnormalised_ntd_step_matches_the_hand_computed_value():
    # teacher slots e1, e2; student slots e1, e1: same-index cosines m = (1, 0)
    q_t = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
    q_s = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])
    s = [1 - 1 / (1 + math.exp(-1.0)), 0.5]                  # 1 - sigmoid(m) = (0.268941, 0.5)
    w = [x / (sum(s) + 1e-6) for x in s]                      # (0.349755, 0.650245)
    branch = w[0] * 0.0 + w[1] * 2.0                          # squared distances (0, 2) -> 1.300487
    assert float(ntd_loss(q_t, q_s)) == pytest.approx(branch, rel=1e-6)
    assert branch == pytest.approx(1.300487, abs=1e-6)

    class Out:                                                # one step's outputs, both branches the same
        def __init__(self, q, logits):
            self.q_local = self.q_global = q
            self.fused_logits, self.fused_mask = logits, torch.ones_like(logits, dtype=torch.bool)
            self.obj_logits, self.obj_mask = logits, torch.ones_like(logits, dtype=torch.bool)

    t_logits, s_logits = torch.tensor([[math.log(3.0), 0.0]]), torch.zeros(1, 2)   # pi_T (3/4, 1/4), pi_S uniform
    kl_hand = 0.75 * math.log(0.75 / 0.5) + 0.25 * math.log(0.25 / 0.5)            # 0.130812
    active = torch.ones(1, dtype=torch.bool)
    steps_s = [(Out(q_s, s_logits), active)] * 2               # two decision steps
    steps_t = [(Out(q_t, t_logits), active)] * 2
    ntd, kl = distillation_terms(steps_s, steps_t, obj_kl=False)
    assert float(ntd) == pytest.approx(4 * branch, rel=1e-6)  # 2 steps x 2 branches
    assert float(kl) == pytest.approx(2 * kl_hand, rel=1e-6)
    _, kl_obj = distillation_terms(steps_s, steps_t, obj_kl=True)   # the addition: object scores' KL too
    assert float(kl_obj) == pytest.approx(4 * kl_hand, rel=1e-6)

    paper = TrainConfig.from_dict(TRAIN_PRESETS["paper-r2r"])
    ld, ntd_avg, kl_avg = distill_objective(paper, ntd, kl, episodes=1, width=1)
    assert float(ld) == pytest.approx(0.5 * 4 * branch + 0.5 * 2 * kl_hand, rel=1e-6)   # 2.600975 + 0.130812
    assert float(ld) == pytest.approx(2.731787, abs=1e-5)
    per_dim, _, _ = distill_objective(TrainConfig(), ntd, kl, episodes=1, width=2)   # the default divides by d
    assert float(per_dim) == pytest.approx(0.5 * 4 * branch / 2 + 0.5 * 2 * kl_hand, rel=1e-6)
    assert float(policy_kl(t_logits, s_logits, torch.ones(1, 2, dtype=torch.bool))) == pytest.approx(kl_hand)


# ---- residual placement (eq. 1, eq. 3) and the distilled queries -----------------------------------------------

def _constant_attention(block_attn, d, value):
    """Attention whose output is ``value`` for every query: values all ``value`` (weights 0, bias), out = I."""
    with torch.no_grad():
        block_attn.v.weight.zero_()
        block_attn.v.bias.fill_(value)
        block_attn.out.weight.copy_(torch.eye(d))
        block_attn.out.bias.zero_()


def _zero_ffn(block):
    with torch.no_grad():
        block.ffn.down.weight.zero_()
        block.ffn.down.bias.zero_()


@pytest.mark.parametrize("residual", [True, False])
def test_block_attention_residual_placement(residual):
    d = 4
    torch.manual_seed(0)
    block = Block(d, 2, 0.0, cross=True, attn_residual=residual).eval()
    _constant_attention(block.cross, d, 0.25)
    _zero_ffn(block)
    x, ctx = torch.randn(1, 3, d), torch.randn(1, 5, d)
    out, _ = block(x, None, ctx)
    expected = x + 0.25 if residual else torch.full_like(x, 0.25)   # eq. 1: Q~ = CoAttn(Q, v, v), no "+ Q"
    assert torch.allclose(out, expected, atol=1e-6)


def _navigator(paper: bool) -> Navigator:
    torch.manual_seed(0)
    cfg = NavigatorConfig(**TINY, text_init=False, img_feat_dim=16).replace(**(PAPER_SWITCHES if paper else {}))
    model = Navigator(cfg).eval()
    nqg, aligner = model.interaction.generator, model.interaction.aligner
    for layer in (*nqg.local_layers, *nqg.global_layers):
        _constant_attention(layer.cross, cfg.hidden_size, 0.5)
        _zero_ffn(layer)
    _constant_attention(aligner.self_layers[0].attn, cfg.hidden_size, -0.75)
    _zero_ffn(aligner.self_layers[0])
    return model


@pytest.mark.parametrize("paper", [True, False])
def test_paper_mode_emits_the_queries_and_aligner_as_written(paper):
    model = _navigator(paper)
    inputs = make_protocol_inputs(model.config, 2)
    seen = {}
    model.interaction.aligner.self_layers[0].register_forward_hook(
        lambda m, args, out: seen.update(inp=args[0], out=out[0]))
    with torch.no_grad():
        txt = model.encode_text(inputs.txt_ids, inputs.txt_mask)
        view = model.encode_panorama(inputs.view_feats, inputs.view_loc, inputs.nav_types, inputs.view_mask)
        out = model.navigate(inputs.nav_inputs(txt, view))
    slots = model.interaction.generator.local_queries.expand(2, -1, -1)
    if paper:   # the queries the NQG emits, no residual and no LayerNorm: every slot is the attention's 0.5
        assert torch.allclose(out.q_local, torch.full_like(out.q_local, 0.5), atol=1e-6)
        assert torch.allclose(out.q_global, torch.full_like(out.q_global, 0.5), atol=1e-6)
        assert torch.allclose(seen["out"], torch.full_like(seen["out"], -0.75), atol=1e-6)   # eq. 3: Q^ = MHSA(Q)
        assert isinstance(model.interaction.aligner.norm, torch.nn.Identity)
        assert isinstance(model.interaction.generator.local_norm, torch.nn.Identity)
    else:       # the defaults: Q0 + 0.5, then a LayerNorm; Q + MHSA(Q)
        assert torch.allclose(out.q_local, torch.nn.functional.layer_norm(slots + 0.5, (32,)), atol=1e-5)
        assert torch.allclose(seen["out"], seen["inp"] - 0.75, atol=1e-6)


def test_paper_presets_switch_every_addition_off_and_leave_the_others_alone():
    teacher, paper = get_config("teacher"), get_config("teacher-paper")
    for name, value in PAPER_SWITCHES.items():
        assert getattr(teacher, name) is True and getattr(paper, name) is value is False
    assert get_config("teacher", paper=True) == paper
    assert {k: v for k, v in paper.to_dict().items() if k not in PAPER_SWITCHES} == \
        {k: v for k, v in teacher.to_dict().items() if k not in PAPER_SWITCHES}
    for name in ("teacher", "student", "dense", "teacher-small", "student-small"):   # existing presets unchanged
        assert not set(PAPER_SWITCHES) & set(PRESETS[name])
    student = get_config("student-paper")
    assert (student.text_layers, student.pano_layers, student.nqg_layers, student.iqa_layers) == (1, 1, 1, 1)
    assert (student.num_local_queries, student.num_global_queries) == (32, 32)
    # the additions' parameters exist only where they are switched on
    on = Navigator(NavigatorConfig(**TINY, text_init=False, obj_feat_dim=8))
    off = Navigator(NavigatorConfig(**TINY, text_init=False, obj_feat_dim=8, **PAPER_SWITCHES))
    for part in (lambda m: m.interaction.generator.slot_dist_scale, lambda m: m.interaction.readout.scorer,
                 lambda m: m.grounding.text_match):
        assert part(on) is not None and part(off) is None
    assert sum(p.numel() for p in off.parameters()) < sum(p.numel() for p in on.parameters())


def test_paper_recipes():
    for name, batch, goal in (("r2r", 12, False), ("reverie", 12, True), ("rxr", 5, False), ("soon", 5, True)):
        recipe = TrainConfig.from_dict(TRAIN_PRESETS[f"paper-{name}"])
        assert (recipe.dataset, recipe.batch_size, recipe.lr, recipe.iters) == (name, batch, 2e-5, 100_000)
        assert set(recipe.pretrain_tasks) == ({"mlm", "sap", "og"} if goal else {"mlm", "sap"})
        assert (recipe.ntd_per_dim, recipe.distill_alpha, recipe.distill_obj_kl) == (False, 0.5, False)
    assert TrainConfig().ntd_per_dim and TrainConfig().distill_obj_kl   # the defaults keep the additions


def test_paper_recipe_iters_stand_unless_given_and_its_dataset_is_checked(tmp_path):
    import argparse

    from qad.commands.train import add_train_args, train_config_from_args
    from qad.errors import ConfigError

    parser = argparse.ArgumentParser()
    add_train_args(parser, default_iters=2000)
    args = parser.parse_args(["--out", str(tmp_path / "r"), "--train-config", "paper-r2r"])
    assert train_config_from_args(args).iters == 100_000
    args = parser.parse_args(["--out", str(tmp_path / "r"), "--train-config", "paper-r2r", "--iters", "7"])
    assert train_config_from_args(args).iters == 7
    assert train_config_from_args(parser.parse_args(["--out", str(tmp_path / "r")])).iters == 2000
    args = parser.parse_args(["--out", str(tmp_path / "r"), "--train-config", "paper-reverie"])
    with pytest.raises(ConfigError, match="pass --dataset reverie"):
        train_config_from_args(args)


# ---- two teachers ------------------------------------------------------------------------------------------------

def _checksum(model) -> float:
    return float(sum(p.detach().double().sum() for p in model.parameters()))


def test_distillation_stage_one_uses_the_pretrained_teacher(tiny_root, tmp_path, monkeypatch):
    from qad.train import stages

    config = tiny_config(tmp_path)
    pre, fin = tmp_path / "teacher-pre", tmp_path / "teacher-fin"
    assert qad_main(["pretrain", *train_args(tiny_root, pre, config)[1:]]) == 0
    assert qad_main(train_args(tiny_root, fin, config, 2, "--val-every", "2")) == 0   # validated: a best/
    seen = {}
    real_pre, real_fin = stages.pretrain_step_factory, stages.distill_step_factory
    monkeypatch.setattr(stages, "pretrain_step_factory",
                        lambda teacher=None: seen.setdefault("pretrain", _checksum(teacher)) and real_pre(teacher))
    monkeypatch.setattr(stages, "distill_step_factory",
                        lambda teacher: seen.setdefault("finetune", _checksum(teacher)) and real_fin(teacher))
    out = tmp_path / "student"
    args = ["distill", "--data-root", str(tiny_root), "--teacher", str(fin), "--pretrain-teacher", str(pre),
            "--student-config", tiny_config(tmp_path, "student.json"), "--iters", "2", "--pretrain-iters", "2",
            "--batch-size", "2", "--val-every", "0", "--val-max-episodes", "1", "--no-progress",
            "--train-config", str(tmp_path / "recipe.json"), "--out", str(out)]
    (tmp_path / "recipe.json").write_text(json.dumps({"ntd_per_dim": False, "distill_obj_kl": False}))
    assert qad_main(args) == 0
    from qad.train.runs import load_run_model

    assert seen["pretrain"] == pytest.approx(_checksum(load_run_model(pre)))
    assert seen["finetune"] == pytest.approx(_checksum(load_run_model(fin, "best")))
    assert seen["pretrain"] != pytest.approx(seen["finetune"])
    teachers = json.loads((out / "teachers.json").read_text())
    assert Path(teachers["pretrain"]).parent == pre.resolve() and Path(teachers["finetune"]).parent == fin.resolve()
    assert (out / "best" / "model.safetensors").exists()
    assert json.loads((out / "finetune" / "train_config.json").read_text())["ntd_per_dim"] is False


# ---- a text encoder by folder -----------------------------------------------------------------------------------

def write_tiny_bert(folder: Path, hidden: int = 32) -> Path:
    from transformers import BertConfig, BertModel

    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", "walk", "turn", "left", "right", "stop", "the", "go",
             "past", "door", "into", "room", "and", "to", "at", "exit", "wait"]
    words += [f"w{i}" for i in range(2100 - len(words))]   # above the 1996 at which MLM's random tokens start
    folder.mkdir(parents=True)
    (folder / "vocab.txt").write_text("\n".join(words) + "\n")
    torch.manual_seed(0)
    config = BertConfig(vocab_size=len(words), hidden_size=hidden, num_hidden_layers=2, num_attention_heads=2,
                        intermediate_size=2 * hidden, max_position_embeddings=128)
    BertModel(config).save_pretrained(str(folder))
    return folder


@pytest.mark.parametrize("bert_width", [32, 48])
def test_text_encoder_folder_is_used_recorded_and_projected_only_when_needed(tiny_root, tmp_path, bert_width):
    from transformers import BertModel

    folder = write_tiny_bert(tmp_path / "bert", bert_width)
    out = tmp_path / "run"
    assert qad_main(train_args(tiny_root, out, tiny_config(tmp_path), 1, "--text-encoder", str(folder))) == 0
    saved = json.loads((out / "last" / "config.json").read_text())
    assert saved["text_encoder"] == str(folder.resolve())
    model = Navigator.from_pretrained(out / "last")
    assert model.text.bert.config.vocab_size == 2100 and model.text.bert.config.hidden_size == bert_width
    assert isinstance(model.text.proj, torch.nn.Identity) is (bert_width == 32)   # navigator width 32
    # the first layer started from the folder's weights (the embeddings are trained, so compare shapes and a
    # layer that the text learning rate moved little would be fragile): the run's tokenizer is the folder's
    from qad.train.data import load_data

    data = load_data(tiny_root, "r2r", ["val_seen"], tokenizer_path=saved["text_encoder"])
    assert data.tokenizer.vocab_size == 2100 and data.tokenizer.encode("walk left")[1:3] == [5, 7]
    original = BertModel.from_pretrained(str(folder))
    assert original.embeddings.word_embeddings.weight.shape == model.text.word_embeddings.weight.shape


# ---- feature augmentation ---------------------------------------------------------------------------------------

def _second_features(tiny_root: Path, tmp_path: Path, scale: float) -> tuple[Path, Path]:
    first = resolve_features(tiny_root, None, None, progress=False).views
    second = tmp_path / f"views_x{scale}.h5"
    with h5py.File(first, "r") as src, h5py.File(second, "w") as dst:
        for key in src:
            dst[key] = src[key][()] * scale
    return Path(first), second


def test_feature_mix_draws_training_episodes_from_every_file_and_validates_on_the_first(tiny_root, tmp_path):
    from qad.env.env import NavEnv
    from qad.train.data import load_data

    first, second = _second_features(tiny_root, tmp_path, 3.0)
    data = load_data(tiny_root, "r2r", ["train", "val_seen"], view_features=first)
    train, val = data.splits["train"], data.splits["val_seen"]

    def draws(seed):
        mix = FeatureMix([data.features, FeatureStore(second)], seed=seed, train_ids={e.instr_id for e in train})
        env = NavEnv(data.graphs, mix)
        picked = []
        for _ in range(20):
            obs = env.reset(train[:2])
            base = data.features.get(obs[0].scan, obs[0].viewpoint)
            picked.append(0 if np.allclose(obs[0].view_feats, base) else 1)
            assert np.allclose(obs[0].view_feats, base) or np.allclose(obs[0].view_feats, 3.0 * base)
            v = env.reset(val)[0]
            assert np.allclose(v.view_feats, data.features.get(v.scan, v.viewpoint))   # validation: the first
        return picked, mix

    picked, mix = draws(7)
    assert 0 < sum(picked) < 20 and sum(mix.draws) == 40            # both files drawn; only training episodes
    assert draws(7)[0] == picked and draws(8)[0] != picked          # seeded


def test_training_with_several_view_feature_files_records_them(tiny_root, tmp_path):
    first, second = _second_features(tiny_root, tmp_path, 0.5)
    out = tmp_path / "run"
    assert qad_main(train_args(tiny_root, out, tiny_config(tmp_path), 2, "--view-features", str(first),
                               str(second), "--seed", "3")) == 0
    info = json.loads((out / "run.json").read_text())
    assert info["view_feature_mix"] == [str(first.resolve()), str(second.resolve())]
    assert info["feature_mix_seed"] == 3 and info["features_read"]["views"] == str(first.resolve())  # validation


# ---- qad bench train and the device check ---------------------------------------------------------------------

def test_bench_train_reports_rates_and_memory(tiny_root, tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert qad_main(["bench", "train", "--presets", "student-paper-small", "--data-root", str(tiny_root),
                     "--batch-size", "2", "--iters", "2", "--warmup", "1", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    (run,) = result["runs"]
    assert run["preset"] == "student-paper-small" and run["device"] == "cpu" and run["batch_size"] == 2
    assert run["iters_per_s"] > 0 and run["samples_per_s"] == pytest.approx(2 * run["iters_per_s"])
    assert run["peak_memory_mb"] > 100 and run["skipped_steps"] == 0
    assert result["protocol"]["timed_iters"] == 2 and result["protocol"]["data_root"] == str(tiny_root)
    assert "| student-paper-small | cpu |" in capsys.readouterr().out


def test_device_check_dry_run_on_cpu(tiny_root, tmp_path):
    from qad.commands.device_check import main

    out = tmp_path / "check"
    assert main(["--device", "cpu", "--data-root", str(tiny_root), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["budget"] == "tiny"
    assert list(summary["stages"]) == ["tests", "features", "bench-train", "bench-efficiency", "paper-teacher"]
    assert all(stage["rc"] == 0 for stage in summary["stages"].values()), summary
    assert "SKIPPED [1]" in (out / "tests.log").read_text() and "needs a CUDA device" in (out / "tests.log").read_text()
    assert json.loads((out / "bench_train.json").read_text())["runs"][0]["device"] == "cpu"
    assert "field" in json.loads((out / "efficiency.json").read_text())
    assert (out / "paper-teacher" / "last" / "model.safetensors").exists()


def test_device_check_training_budget_is_cut_to_what_is_left():
    import argparse

    from qad.commands.device_check import stages

    args = argparse.Namespace(out="o", device="cuda", budget="full", data_root="d", tests_dir="t", train_minutes=4.0)

    def training(remaining=None):
        (_, command, timeout), = [stage for stage in stages(args, remaining) if stage[0] == "paper-teacher"]
        return float(command[command.index("--time-budget") + 1]), timeout, command

    minutes, timeout, command = training()
    assert minutes == 4.0 and "teacher-paper" in command and "paper-r2r" in command and "cuda" in command
    minutes, timeout, _ = training(remaining=200)           # 200 s left: 75 s for start-up and the final validation
    assert minutes == pytest.approx(125 / 60, abs=0.01) and timeout == pytest.approx(200, abs=1)
    assert training(remaining=1000)[0] == 4.0               # never more than --train-minutes


def test_device_check_without_cuda_skips_with_the_reason(tmp_path, monkeypatch):
    from qad.commands.device_check import main

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(["--device", "cuda", "--out", str(tmp_path)]) == 0
    stages = json.loads((tmp_path / "summary.json").read_text())["stages"]
    assert stages and all("no CUDA device" in stage["skipped"] for stage in stages.values())


# ---- the GPU path (skipped without CUDA) --------------------------------------------------------------------------

@pytest.mark.cuda
@needs_cuda
def test_cuda_bf16_training_steps_save_and_resume(tiny_root, tmp_path):
    out = tmp_path / "run"
    config = tiny_config(tmp_path)
    assert qad_main(train_args(tiny_root, out, config, 2, "--device", "cuda")) == 0
    state = json.loads((out / "last" / "trainer_state.json").read_text())
    assert state["iter"] == 2 and state["train_config"]["amp"] is True   # bfloat16 autocast on CUDA
    assert state.get("nonfinite_steps", 0) == 0
    before = Navigator.from_pretrained(out / "last").state_dict()
    assert qad_main(["train", "--out", str(out), "--resume", "--device", "cuda", "--no-progress"]) == 0
    assert json.loads((out / "last" / "trainer_state.json").read_text())["iter"] == 2
    after = Navigator.from_pretrained(out / "last").state_dict()   # saved from the GPU, read on the CPU
    assert all(torch.equal(before[k], after[k]) for k in before)
    assert all(torch.isfinite(v).all() for v in after.values() if v.is_floating_point())


@pytest.mark.cuda
@needs_cuda
def test_cuda_predict_equals_cpu_within_tolerance(tiny_root, tmp_path):
    out = tmp_path / "run"
    assert qad_main(train_args(tiny_root, out, tiny_config(tmp_path), 2)) == 0
    model = Navigator.from_pretrained(out / "last").eval()
    inputs = make_protocol_inputs(model.config, 2)

    def logits(m, device):
        from qad.eval.efficiency import _inputs_to

        x = _inputs_to(inputs, device)
        with torch.no_grad():
            txt = m.encode_text(x.txt_ids, x.txt_mask)
            view = m.encode_panorama(x.view_feats, x.view_loc, x.nav_types, x.view_mask)
            return m.navigate(x.nav_inputs(txt, view)).fused_logits.float().cpu()

    cpu = logits(model, "cpu")
    gpu = logits(Navigator.from_pretrained(out / "last").cuda().eval(), "cuda")
    assert torch.allclose(cpu, gpu, atol=1e-3, rtol=1e-3)
    preds = {}
    for device in ("cpu", "cuda"):
        target = tmp_path / f"preds_{device}.json"
        assert qad_main(["predict", "--run", str(out), "--data-root", str(tiny_root), "--split", "val_unseen",
                         "--device", device, "--out", str(target)]) == 0
        preds[device] = {p["instr_id"]: [step[0] for step in p["trajectory"]] for p in json.loads(target.read_text())}
    assert preds["cpu"] == preds["cuda"]
