"""The episode viewer: its record on the tiny root, the self-contained page, and the pages in headless Chromium."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import running_in_ci
from qad.cli import main
from qad.models import Navigator, get_config

try:
    from qad.train.data import load_data
except ImportError:   # before train/trainer.py was split
    from qad.train.trainer import load_data
from qad.viz import Section, write_report
from qad.viz.episode import episode_html, episode_pages, episode_record, write_episode_html

TINY_MODEL = dict(hidden_size=32, num_heads=2, text_layers=1, pano_layers=1, nqg_layers=1, iqa_layers=1,
                  num_local_queries=4, num_global_queries=4, text_init=False)


class NeverStops(Navigator):
    """Random weights whose STOP is never the argmax, so that the agent walks until its step limit."""

    def navigate(self, x, return_attentions=False):
        out = super().navigate(x, return_attentions)
        out.fused_logits = out.fused_logits.clone()
        out.fused_logits[:, 0] = -50.0
        return out


def tiny(seed=0, cls=NeverStops, **changes):
    torch.manual_seed(seed)
    return cls(get_config("student", **{**TINY_MODEL, **changes})).eval()


@pytest.fixture
def data(tiny_root):
    return load_data(tiny_root, "r2r", ["train", "val_seen"], progress=False)


@pytest.fixture
def record(data):
    ep = next(e for e in data.splits["val_seen"] if e.instr_id == "4_0")     # a2 -> a3 -> a4 on scanA
    return episode_record(tiny(0), data, ep, student=tiny(1, hidden_size=32), max_steps=4)


def test_record_follows_the_rollout_decision_by_decision(record, data):
    graph = data.graphs["scanA"]
    vp = graph.viewpoints
    assert record["instr_id"] == "4_0" and record["scan"] == "scanA" and record["models"] == ["teacher", "student"]
    assert [vp[i] for i in record["reference"]] == ["a2", "a3", "a4"] and [vp[i] for i in record["goals"]] == ["a4"]
    assert record["tokens"][0] == "[CLS]" and record["tokens"][-1] == "[SEP]" and "walk" in record["tokens"]
    assert sorted(map(tuple, record["graph"]["edges"])) == sorted(
        (min(graph.index[a], graph.index[b]), max(graph.index[a], graph.index[b]))
        for a, b in [("a0", "a1"), ("a1", "a2"), ("a2", "a3"), ("a3", "a4"), ("a4", "a1")])
    steps = record["steps"]
    assert len(steps) == 4                                       # never stops: one decision per step allowed
    assert steps[0]["position"] == graph.index["a2"] and steps[0]["visited"] == [graph.index["a2"]]
    assert sorted(steps[0]["frontier"]) == sorted(graph.index[n] for n in ("a1", "a3"))
    decisions = [s["position"] for s in steps]
    for k, s in enumerate(steps):
        assert s["step"] == k
        assert s["action"] is not None and s["action"] in s["frontier"]       # the argmax is a frontier node
        if k + 1 < len(steps):
            assert steps[k + 1]["position"] == s["action"]                   # ...and the next decision's place
            assert set(steps[k + 1]["visited"]) == set(s["visited"]) | {s["action"]}
        fused = {c["node"]: c for c in s["candidates"] if c["fused"] is not None}
        assert set(fused) == {None, *s["frontier"]}                          # STOP and the frontier
        assert max(fused.values(), key=lambda c: c["fused"])["node"] == s["action"]
        assert abs(sum(c["fused_p"] for c in fused.values()) - 1) < 1e-3
        assert fused[None]["fused"] == -50.0 and fused[None]["fused_p"] < 1e-6
        local = {c["node"] for c in s["candidates"] if c["local"] is not None}
        nbrs = {graph.index[c.viewpoint] for c in graph.candidates_idx(s["position"])}
        assert local == {None} | nbrs                                        # local scores: STOP + neighbours
        att = s["text_attention"]
        assert len(att) == len(record["tokens"]) and abs(sum(att) - 1) < 1e-3
        sim = np.array(s["query_similarity"]["matrix"])
        assert sim.shape == (8, 8) and np.all(np.abs(sim) <= 1 + 1e-6)
        assert len(s["student"]["candidates"]) == len(s["candidates"])
    # the route of the last decision is the start of the final trajectory (argmax then walks to its best stop)
    traj = record["trajectory"]
    route = steps[-1]["route"]
    assert traj[: len(route)] == route and route[-1] == decisions[-1]
    it = iter(route)
    assert all(any(n == d for n in it) for d in decisions)               # the decisions' places, in order
    json.dumps(record, allow_nan=False)                                       # JSON-able, no NaN


def test_query_similarity_of_a_model_with_itself_has_a_unit_diagonal(data):
    ep = data.splits["val_seen"][0]
    rec = episode_record(tiny(3), data, ep, student=tiny(3), max_steps=2)
    for s in rec["steps"]:
        assert np.allclose(np.diag(s["query_similarity"]["matrix"]), 1.0, atol=1e-4)
        assert s["student"]["action"] == s["action"]
    single = episode_record(tiny(3), data, ep, max_steps=2)
    assert single["models"] == ["teacher"] and "query_similarity" not in single["steps"][0]


def test_text_attention_is_the_aligners_attention(data):
    """The record's attention is IQA's last-layer text attention, mean over heads and slots (checked by hand)."""
    from qad.env import NavEnv
    try:
        from qad.agent.rollout import rollout
    except ImportError:
        from qad.train.rollout import rollout

    model, ep = tiny(5), data.splits["val_seen"][0]
    rec = episode_record(model, data, ep, max_steps=2)
    env = NavEnv(data.graphs, data.features, max_steps=2)
    with torch.no_grad():
        res = rollout(model, env, [ep], data.tokenizer, "argmax", attentions=True)
    probs = res.steps[1].outputs.attentions["iqa_text"][-1][0]                 # [H, K, L]
    assert np.allclose(rec["steps"][1]["text_attention"], probs.mean((0, 1)).numpy(), atol=1e-4)
    dense = episode_record(tiny(5, interaction="dense", use_nqg=False, use_iqa=False), data, ep, max_steps=2)
    assert dense["steps"][0]["text_attention"] is None                        # no aligner: said on the page


def test_page_is_self_contained_and_carries_every_step(record, tmp_path):
    page = write_episode_html(record, tmp_path / "ep.html").read_text()
    assert "http://" not in page and "https://" not in page
    assert not re.search(r"""<(script|img|link|iframe)[^>]*\b(src|href)\s*=""", page, re.I)
    assert "url(" not in page.replace("url(#arrow)", "")
    data = re.search(r'<script type="application/json" id="qad-record">(.*?)</script>', page, re.S)[1]
    assert json.loads(data)["steps"] == json.loads(json.dumps(record))["steps"]
    assert "window.qadSetStep" in page and 'id="slider"' in page
    tricky = dict(record, title="a </script><b>x</b>", instruction="</script><!--")
    page = episode_html(tricky)
    assert page.count("</script>") == 2 and "<b>x</b>" not in page


def test_viz_episode_command(tiny_root, tmp_path, capsys):
    for name, seed in (("teacher", 0), ("student", 1)):
        tiny(seed, cls=Navigator).save_pretrained(tmp_path / name / "best")
    out = tmp_path / "ep.html"
    assert main(["viz", "episode", "--run", str(tmp_path / "teacher"), "--student", str(tmp_path / "student"),
                 "--data-root", str(tiny_root), "--split", "val_unseen", "--instr-id", "5_1", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    rec = json.loads(re.search(r'id="qad-record">(.*?)</script>', out.read_text(), re.S)[1])
    assert rec["instr_id"] == "5_1" and rec["models"] == ["teacher", "student"] and rec["steps"]
    assert main(["viz", "episode", "--run", str(tmp_path / "teacher"), "--data-root", str(tiny_root),
                 "--split", "val_unseen", "--instr-id", "nope", "--out", str(tmp_path / "x.html")]) == 2
    assert main(["viz", "episode", "--run", str(tmp_path / "teacher"), "--data-root", str(tiny_root),
                 "--instr-id", "5_1", "--out", str(tmp_path / "x.png")]) == 2
    assert "no such episode" in capsys.readouterr().err and not (tmp_path / "x.html").exists()


# ---- pictures checked as a person would: headless Chromium --------------------------------------------------

def chromium() -> str:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    reason = "no chromium/chromium-browser binary on PATH (make browser installs Debian's chromium)"
    if running_in_ci():
        pytest.fail(f"{reason}; CI (CI=true) runs the browser checks, so they may not skip", pytrace=False)
    pytest.skip(reason)


def browse(url: str, *args: str, size: str = "1280,1000") -> tuple[str, list[str]]:
    """Load ``url`` in headless Chromium with ``args`` (e.g. ``--dump-dom``); returns stdout and the page's
    console messages (Chromium logs every console message and uncaught error as a CONSOLE line)."""
    cmd = [chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-extensions",
           "--enable-logging=stderr", "--v=0", "--virtual-time-budget=3000", f"--window-size={size}", *args, url]
    env = dict(os.environ, HOME=os.environ.get("HOME", "/tmp"))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    console = [line for line in proc.stderr.splitlines() if ":CONSOLE" in line or "Uncaught" in line]
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout, console


def svg_of(dom: str, ident: str) -> str:
    m = re.search(rf'<svg[^>]*id="{ident}".*?</svg>', dom, re.S)
    assert m, f"no svg#{ident} in the page"
    return m[0]


def screenshot_colours(path: Path) -> int:
    import matplotlib.image as mpimg

    rgb = mpimg.imread(path)[..., :3]
    return len(np.unique((rgb * 31).round().reshape(-1, 3), axis=0))


def test_browser_console_check_catches_errors(tmp_path):
    bad = tmp_path / "bad.html"
    bad.write_text("<html><body><script>document.body.textContent = 'x'; null.nothing;</script></body></html>")
    _, console = browse(bad.as_uri(), "--dump-dom")
    assert any("Uncaught TypeError" in line for line in console)


def test_viewer_in_the_browser_slider_changes_the_drawing(record, tmp_path):
    page = write_episode_html(record, tmp_path / "ep.html")
    doms = {}
    for k in (0, 2, 3):
        dom, console = browse(page.as_uri() + f"#step={k}", "--dump-dom")
        assert console == [], console
        assert 'data-rendered="1"' in dom and f'data-step="{k}"' in dom
        doms[k] = dom
    maps = {k: svg_of(d, "map") for k, d in doms.items()}
    assert len(set(maps.values())) == 3                                  # each step is drawn differently
    for k, m in maps.items():
        s = record["steps"][k]
        assert m.count('class="visited"') == len(s["visited"]) and m.count('class="frontier"') == len(s["frontier"])
        assert re.search(rf'class="agent" data-node="{s["position"]}"', m)
        assert m.count('class="goal"') == 1 and 'class="reference"' in m and 'class="action"' in m
    bars = svg_of(doms[2], "scores")
    assert len(re.findall(r'class="bar bar-fused"', bars)) == len(record["steps"][2]["frontier"]) + 1
    assert svg_of(doms[0], "similarity").count('class="sim-cell"') == 64
    assert svg_of(doms[0], "similarity") != svg_of(doms[3], "similarity")
    dom, _ = browse(page.as_uri() + "#step=99", "--dump-dom")              # clamped to the last decision
    assert f'data-step="{len(record["steps"]) - 1}"' in dom
    shot = tmp_path / "shot.png"
    browse(page.as_uri() + "#step=1", f"--screenshot={shot}")
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and screenshot_colours(shot) > 30


def test_demo_style_report_in_the_browser(record, tmp_path):
    """The report page as the demo writes it, with an episode page linked from it: both render, no errors."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    from qad.viz.charts import plot_curves

    log = tmp_path / "log.jsonl"
    log.write_text("\n".join(json.dumps({"iter": i, "loss": 1 / (i + 1), "sr": i / 10}) for i in range(10)))
    curves = plot_curves(log, tmp_path / "figures" / "curves.png")
    write_episode_html(record, tmp_path / "episodes" / "4_0.html")
    _, html_path = write_report(tmp_path, "qad demo", [
        Section("Results", "SR in %.", tables=[[{"model": "teacher", "sr": 12.5}, {"model": "student", "sr": 10.0}]]),
        Section("Episode viewer", "- [4_0](episodes/4_0.html): 4 decisions"),
        Section("Training curves", "", images=[curves])])
    dom, console = browse(html_path.as_uri(), "--dump-dom")
    assert console == [], console
    assert 'href="episodes/4_0.html"' in dom and "<table>" in dom and "data:image/png;base64," in dom
    shot = tmp_path / "report.png"
    browse(html_path.as_uri(), f"--screenshot={shot}")
    assert screenshot_colours(shot) > 30
    linked = (tmp_path / "episodes" / "4_0.html").as_uri()
    dom, console = browse(linked, "--dump-dom")
    assert console == [] and 'data-rendered="1"' in dom


def test_episode_pages_for_the_demo_report(data, tmp_path):
    """What the demo's report step calls: one page per shown episode, and the section that links them."""
    from qad.viz.report import markdown_to_html

    tiny(0, cls=Navigator).save_pretrained(tmp_path / "teacher" / "best")
    tiny(1, cls=Navigator).save_pretrained(tmp_path / "student" / "best")
    eps = data.splits["val_seen"][:2]
    section = episode_pages(tmp_path, tmp_path / "teacher", data, "val_seen", eps,
                            student_run=tmp_path / "student" / "best")
    for ep in eps:
        page = tmp_path / "episodes" / f"{ep.instr_id}.html"
        assert page.is_file() and f'href="episodes/{ep.instr_id}.html"' in markdown_to_html(section.text)
        rec = json.loads(re.search(r'id="qad-record">(.*?)</script>', page.read_text(), re.S)[1])
        assert rec["instr_id"] == ep.instr_id and rec["models"] == ["teacher", "student"]


def test_a_narrower_student_meets_the_teacher_through_its_projection(data):
    from qad.train.distill import QueryProjection

    ep = data.splits["val_seen"][0]
    student = tiny(2, hidden_size=16)
    torch.manual_seed(0)
    projection = QueryProjection(16, 32)
    rec = episode_record(tiny(0), data, ep, student=student, projection=projection, max_steps=2)
    sims = [np.array(s["query_similarity"]["matrix"]) for s in rec["steps"]]
    assert all(m.shape == (8, 8) and np.all(np.abs(m) <= 1 + 1e-6) for m in sims)
    assert episode_record(tiny(0), data, ep, student=student, max_steps=2)["steps"][0]["query_similarity"] is None
