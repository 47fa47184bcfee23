"""Pictures and the run report: each picture is rendered headless and its pixels inspected."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import write_connectivity
from qad.cli import main
from qad.data.graph import GraphStore, parse_connectivity
from qad.errors import ConfigError, DataError
from qad.viz import (
    Section,
    floor_assignment,
    load_rows,
    plot_curves,
    plot_query_pca,
    plot_query_similarity,
    plot_tradeoff,
    plot_trajectory,
    write_report,
)
from qad.viz.queries import cosine_matrix
from qad.viz.trajectory import PATH_COLORS, REFERENCE_COLOR

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def picture(path: Path) -> np.ndarray:
    """Assert ``path`` is a non-blank PNG of reasonable size; returns its RGB pixels ``[H, W, 3]``."""
    import matplotlib.image as mpimg

    assert path.is_file()
    assert path.read_bytes()[:8] == PNG_MAGIC
    assert path.stat().st_size > 10_000
    rgb = mpimg.imread(path)[..., :3]
    assert rgb.std() > 0.05
    colours = np.unique((rgb * 15).round().reshape(-1, 3), axis=0)
    assert len(colours) >= 8, f"only {len(colours)} colours: blank-looking picture"
    return rgb


def pixels_near(rgb: np.ndarray, hex_colour: str, tol: float = 0.08) -> int:
    target = np.array([int(hex_colour[k:k + 2], 16) / 255 for k in (1, 3, 5)])
    return int((np.abs(rgb - target).max(axis=-1) < tol).sum())


# Two floors 3 m apart joined by a staircase (s0, s1), z in metres (camera height above each floor).
TWO_FLOORS = {
    "g0": (0, 0, 1.5), "g1": (3, 0, 1.5), "g2": (3, 3, 1.5), "g3": (0, 3, 1.5),
    "s0": (5, 0, 2.4), "s1": (6, 0, 3.4),
    "u0": (8, 0, 4.5), "u1": (8, 3, 4.5), "u2": (5, 3, 4.5),
}
TWO_FLOOR_EDGES = [("g0", "g1"), ("g1", "g2"), ("g2", "g3"), ("g3", "g0"), ("g1", "s0"), ("s0", "s1"),
                   ("s1", "u0"), ("u0", "u1"), ("u1", "u2")]
UP_PATH = ["g0", "g1", "s0", "s1", "u0", "u1"]


def test_floor_assignment_splits_at_gaps_between_dense_levels():
    z = np.array([1.5] * 10 + [2.0, 2.6, 3.4, 4.0] + [4.5] * 8)  # a staircase between two floors
    floors = floor_assignment(z)
    assert floors[:10].tolist() == [0] * 10 and floors[-8:].tolist() == [1] * 8
    assert floors[10:14].tolist() == [0, 0, 1, 1]  # stair viewpoints go to the nearer floor
    assert floor_assignment(np.array([1.5, 1.52, 1.6, 2.8])).tolist() == [0, 0, 0, 0]  # 1.2 m: same floor
    assert floor_assignment(np.array([1.5, 1.5, 1.5, 5.0])).tolist() == [0, 0, 0, 1]   # a lone far viewpoint
    assert floor_assignment(np.array([7.0])).tolist() == [0]


def test_floor_assignment_separates_real_multi_storey_scans(shared_data):
    scans = sorted({ep["scan"] for ep in json.loads((shared_data / "R2R" / "R2R_val_unseen.json").read_text())})
    tall = 0
    for scan in scans:
        _, _, pos, _, _ = parse_connectivity(shared_data / "connectivity" / f"{scan}_connectivity.json")
        floors = floor_assignment(pos[:, 2])
        assert floors.min() == 0 and set(floors.tolist()) == set(range(floors.max() + 1))
        if np.ptp(pos[:, 2]) > 3.0:  # every storey is >= ~2.5 m: a taller scan has several floors
            tall += 1
            assert floors.max() >= 1, scan
    assert tall >= 3


def test_plot_trajectory_two_floors_draws_every_route(make_graph, tmp_path):
    graph = make_graph(TWO_FLOORS, TWO_FLOOR_EDGES)
    assert floor_assignment(graph.positions[:, 2]).tolist() == [0, 0, 0, 0, 0, 1, 1, 1, 1]
    paths = {"agent": ["g0", "g0", "g1", "s0", "s1", "u0", "u0"], "lost": ["g0", "g3", "g2"]}
    out = plot_trajectory(graph, paths, tmp_path / "two.png", reference=UP_PATH,
                          instruction="Go up the stairs and stop by the far window. " * 4, title="two floors")
    rgb = picture(out)
    assert rgb.shape[1] > 1.4 * rgb.shape[0]  # two panels side by side
    assert pixels_near(rgb, PATH_COLORS[0]) > 200 and pixels_near(rgb, PATH_COLORS[1]) > 200
    one = picture(plot_trajectory(graph, {"lost": paths["lost"]}, tmp_path / "one.png", goals=["g2"]))
    assert one.shape[1] < 1.4 * one.shape[0]  # only the ground floor is touched
    assert pixels_near(one, PATH_COLORS[0]) > 200 and pixels_near(one, PATH_COLORS[1]) < 20  # colours by order


def test_plot_trajectory_formats_and_bad_input(make_graph, tmp_path):
    graph = make_graph(TWO_FLOORS, TWO_FLOOR_EDGES)
    svg = plot_trajectory(graph, {"a": UP_PATH}, tmp_path / "t.svg", reference=UP_PATH)
    assert svg.read_text().lstrip().startswith("<?xml") and "<svg" in svg.read_text()
    pdf = plot_trajectory(graph, {"a": UP_PATH}, tmp_path / "t.pdf")
    assert pdf.read_bytes()[:5] == b"%PDF-"
    with pytest.raises(ValueError, match="nowhere"):
        plot_trajectory(graph, {"a": ["g0", "nowhere"]}, tmp_path / "bad.png")
    with pytest.raises(ConfigError, match="unsupported picture format"):
        plot_trajectory(graph, {"a": UP_PATH}, tmp_path / "t.jpg")
    assert not (tmp_path / "bad.png").exists() and not (tmp_path / "t.jpg").exists()


def test_plot_trajectory_real_scan(shared_data, tmp_path):
    episode = json.loads((shared_data / "R2R" / "R2R_val_unseen.json").read_text())[0]
    graph = GraphStore(shared_data)[episode["scan"]]
    ref = episode["path"]
    detour = graph.path(ref[0], graph.viewpoints[0]) + graph.path(graph.viewpoints[0], ref[-1])[1:]
    out = plot_trajectory(graph, {"shortest": graph.path(ref[0], ref[-1]), "detour": detour},
                          tmp_path / "real.png", reference=ref, instruction=episode["instructions"][0])
    rgb = picture(out)
    assert pixels_near(rgb, PATH_COLORS[1]) > 200
    assert pixels_near(rgb, REFERENCE_COLOR, tol=0.3) > 100  # drawn translucent


def _write_preds(path: Path, trajectories: dict[str, list[str]]) -> Path:
    path.write_text(json.dumps([{"instr_id": i, "trajectory": [[vp, 0.0, 0.0] for vp in vps]}
                                for i, vps in trajectories.items()]))
    return path


def _two_floor_root(root: Path) -> Path:
    write_connectivity(root / "connectivity" / "house_connectivity.json", TWO_FLOORS, TWO_FLOOR_EDGES)
    record = {"distance": 9.2, "scan": "house", "path_id": 11, "path": UP_PATH, "heading": 1.57,
              "instructions": ["Walk to the stairs, go up and stop at the end of the landing.", "b", "c"]}
    (root / "R2R").mkdir(parents=True)
    (root / "R2R" / "R2R_val_unseen.json").write_text(json.dumps([record]))
    return root


def test_viz_trajectory_command_tiny_root(tmp_path, capsys):
    root = _two_floor_root(tmp_path / "root")
    good = _write_preds(tmp_path / "good.json", {"11_0": UP_PATH, "11_1": UP_PATH[:3]})
    short = _write_preds(tmp_path / "short.json", {"11_0": ["g0", "g3", "g2", "g1", "s0"]})
    out = tmp_path / "cmd.png"
    args = ["viz", "trajectory", "--data-root", str(root), "--instr-id", "11_0", "--out", str(out),
            "--preds", str(good), "--preds", str(short)]
    assert main(args + ["--label", "teacher", "--label", "student"]) == 0
    rgb = picture(out)
    assert rgb.shape[1] > 1.4 * rgb.shape[0]
    assert pixels_near(rgb, PATH_COLORS[0]) > 200 and pixels_near(rgb, PATH_COLORS[1]) > 200

    capsys.readouterr()
    assert main(args + ["--label", "only-one"]) == 2
    assert "--label" in capsys.readouterr().err
    assert main([*args[:5], "11_2", *args[6:]]) == 2  # no such episode
    assert "11_2" in capsys.readouterr().err
    missing = _write_preds(tmp_path / "missing.json", {"11_1": UP_PATH})
    assert main([*args[:8], "--preds", str(missing)]) == 2
    err = capsys.readouterr().err
    assert "missing.json" in err and "11_0" in err
    jump = _write_preds(tmp_path / "jump.json", {"11_0": ["g0", "u1"]})
    assert main([*args[:8], "--preds", str(jump)]) == 2
    err = capsys.readouterr().err
    assert "jump.json" in err and "11_0" in err and "non-adjacent" in err


def test_viz_trajectory_command_real_data(shared_data, tmp_path):
    episode = json.loads((shared_data / "R2R" / "R2R_val_unseen.json").read_text())[1]
    instr_id = f"{episode['path_id']}_0"
    preds = _write_preds(tmp_path / "gt.json", {instr_id: episode["path"]})
    stop_early = _write_preds(tmp_path / "early.json", {instr_id: episode["path"][:2]})
    out = tmp_path / "real_cmd.png"
    assert main(["viz", "trajectory", "--data-root", str(shared_data), "--dataset", "r2r", "--split", "val_unseen",
                 "--preds", str(preds), "--preds", str(stop_early), "--instr-id", instr_id, "--out", str(out)]) == 0
    rgb = picture(out)
    assert pixels_near(rgb, PATH_COLORS[0]) > 100 and pixels_near(rgb, PATH_COLORS[1]) > 50


def _queries(rng, k=16, d=32, noise=0.0, base=None):
    base = base or {b: rng.normal(size=(k, d)) for b in ("local", "global")}
    return base, {b: base[b] + noise * rng.normal(size=base[b].shape) for b in base}


def test_cosine_matrix_and_query_pictures(tmp_path):
    rng = np.random.default_rng(0)
    teacher, student = _queries(rng, noise=0.2)
    sim = cosine_matrix(teacher["local"], teacher["local"])
    assert sim.shape == (16, 16) and np.allclose(np.diag(sim), 1.0)
    assert np.allclose(cosine_matrix(teacher["local"], -2 * teacher["local"]).diagonal(), -1.0)
    stages = {f"stage {n}": _queries(rng, noise=s, base=teacher) for n, s in [(1, 3.0), (2, 0.3)]}
    picture(plot_query_similarity(teacher, student, tmp_path / "sim.png"))
    tall = picture(plot_query_similarity(None, None, tmp_path / "sim_stages.png", stages=stages))
    assert tall.shape[0] > 1.4 * picture(tmp_path / "sim.png").shape[0]  # one row per stage
    pca = picture(plot_query_pca(None, None, tmp_path / "pca.png", stages=stages))
    assert pixels_near(pca, "#1f77b4") > 100 and pixels_near(pca, "#ff7f0e") > 100
    picture(plot_query_pca({"global": teacher["global"]}, {"global": student["global"]}, tmp_path / "pca1.png"))
    with pytest.raises(ValueError, match=r"\[K, d\]"):
        plot_query_similarity(teacher, {"local": student["local"][:, :8], "global": student["global"]},
                              tmp_path / "bad.png")
    with pytest.raises(ValueError, match="either"):
        plot_query_pca(teacher, student, tmp_path / "bad.png", stages=stages)


def test_load_rows_merge_format(tmp_path):
    path = tmp_path / "results.json"
    path.write_text(json.dumps({
        "models": {"teacher": {"GFLOPs": 45.56, "params": 150_780_000},
                   "student": {"gflops": 1.92, "params": 9_560_000},
                   "not-evaluated": {"gflops": 3.0}},
        "results": {"teacher": {"sr": 77.1, "spl": 69.0},
                    "student": {"summary": {"sr": 74.2, "spl": 65.3}, "per_episode": []},
                    "GOAT": {"sr": 75.0, "gflops": 300.0}},
    }))
    rows = {r["name"]: r for r in load_rows(path)}
    assert set(rows) == {"teacher", "student", "GOAT"}
    assert rows["teacher"]["gflops"] == 45.56 and rows["teacher"]["spl"] == 69.0
    assert rows["student"]["sr"] == 74.2 and rows["student"]["params"] == 9_560_000
    assert rows["GOAT"]["gflops"] == 300.0 and "params" not in rows["GOAT"]
    rgb = picture(plot_tradeoff(list(rows.values()), tmp_path / "trade.png"))
    assert rgb.shape[1] > rgb.shape[0]

    for bad, record in [({"results": {"x": {"sr": 50}}}, "x"),                       # no gflops anywhere
                        ({"models": {"y": {"gflops": 1}}, "results": {"y": {"spl": 3}}}, "y"),  # no sr
                        ({"models": {"z": {"gflops": 1}}, "results": {"z": {"sr": 140}}}, "z")]:
        path.write_text(json.dumps(bad))
        with pytest.raises(DataError, match=record) as err:
            load_rows(path)
        assert err.value.record == record and err.value.path == str(path)
    path.write_text("{not json")
    with pytest.raises(DataError, match="malformed"):
        load_rows(path)


def test_viz_tradeoff_command(tmp_path):
    results = tmp_path / "merged.json"
    results.write_text(json.dumps({"models": {"a": {"gflops": 2.0}, "b": {"gflops": 40.0}},
                                   "results": {"a": {"sr": 60.0}, "b": {"sr": 70.0}}}))
    out = tmp_path / "tradeoff.png"
    assert main(["viz", "tradeoff", "--results", str(results), "--out", str(out)]) == 0
    picture(out)
    assert main(["viz", "tradeoff", "--results", str(tmp_path / "none.json"), "--out", str(out)]) == 2


def _write_log(path: Path, n: int = 40) -> Path:
    lines = []
    for k in range(n):
        it = 100 * k
        rec = {"iter": it, "loss": 3.0 * np.exp(-k / 10), "loss/ntd": np.exp(-k / 6),
               "lr": 1e-4 * min(1.0, (k + 1) / 5), "phase": "train", "note": None}
        if k % 10 == 9:
            rec.update({"val_unseen/sr": 30 + k, "val_unseen/spl": 25 + k, "val_unseen/ne": 8 - k / 10})
        lines.append(json.dumps(rec))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_plot_curves_groups_and_errors(tmp_path):
    log = _write_log(tmp_path / "train.jsonl")
    full = picture(plot_curves(log, tmp_path / "curves.png"))
    few = picture(plot_curves(log, tmp_path / "loss.png", keys=["loss"]))
    assert full.shape[0] > 2.5 * few.shape[0]  # losses, rates, lr and other panels vs one
    with pytest.raises(DataError, match="nope"):
        plot_curves(log, tmp_path / "x.png", keys=["nope"])
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"iter": 0, "loss": 1.0}\n{"loss": 2.0}\n')
    with pytest.raises(DataError, match="iter") as err:
        plot_curves(bad, tmp_path / "x.png")
    assert err.value.record == "record 2"
    bad.write_text('{"iter": 0, "loss": 1.0}\n{"iter": 1, "loss"\n')
    with pytest.raises(DataError) as err:
        plot_curves(bad, tmp_path / "x.png")
    assert err.value.record == "line 2"
    bad.write_text('{"iter": 0, "phase": "warmup"}\n')
    with pytest.raises(DataError, match="no numeric"):
        plot_curves(bad, tmp_path / "x.png")
    assert not (tmp_path / "x.png").exists()


def test_viz_curves_command(tmp_path):
    log = _write_log(tmp_path / "train.jsonl")
    out = tmp_path / "c.png"
    assert main(["viz", "curves", "--log", str(log), "--out", str(out)]) == 0
    picture(out)


def test_write_report_markdown_and_self_contained_html(tmp_path):
    run = tmp_path / "run"
    log = _write_log(tmp_path / "train.jsonl")
    image = plot_curves(log, run / "pics" / "curves.png")
    rows = [{"model": "teacher", "SR": 77.123456, "params": 150780000}, {"model": "student | small", "SR": 74.2}]
    sections = [Section("Results", "Student vs **teacher** on `val_unseen`:\n\n- SR in %\n- <b>raw</b> text",
                        tables=[rows], images=[Path("pics/curves.png")]),
                Section("Curves", "", images=[image])]
    md_path, html_path = write_report(run, "Run 1 & notes", sections)
    md = md_path.read_text()
    assert "# Run 1 & notes" in md and "## Results" in md
    assert "| model | SR | params |" in md and "| teacher | 77.12 | 150,780,000 |" in md
    assert "student \\| small" in md and md.count("](pics/curves.png)") == 2
    page = html_path.read_text()
    assert "<table>" in page and "<th>SR</th>" in page and '<td class="num">77.12</td>' in page
    assert "<td>student | small</td>" in page and "<td></td>" in page  # missing cell left blank
    assert "<strong>teacher</strong>" in page and "<code>val_unseen</code>" in page and "<li>SR in %</li>" in page
    assert "&lt;b&gt;raw&lt;/b&gt;" in page and "Run 1 &amp; notes" in page
    assert "pics/curves.png" not in page.replace("curves.png</figcaption>", "")  # nothing linked outside
    payloads = page.split('src="data:image/png;base64,')[1:]
    assert len(payloads) == 2
    assert base64.b64decode(payloads[0].split('"')[0]) == image.read_bytes()


def test_write_report_bad_image_writes_nothing(tmp_path):
    run = tmp_path / "run"
    with pytest.raises(DataError, match="cannot read image") as err:
        write_report(run, "t", [Section("Pictures", "x", images=["missing.png"])])
    assert err.value.record == "Pictures"
    run.mkdir()
    (run / "notes.txt").write_text("x")
    with pytest.raises(DataError, match="cannot embed"):
        write_report(run, "t", [Section("Pictures", images=["notes.txt"])])
    assert not (run / "report.md").exists() and not (run / "report.html").exists()


def test_viz_trajectory_command_reverie_goal_set(tiny_root, tmp_path):
    preds = _write_preds(tmp_path / "rvr.json", {"9_7_0": ["a0", "a1", "a4", "a3"]})
    out = tmp_path / "rvr.png"
    assert main(["viz", "trajectory", "--data-root", str(tiny_root), "--dataset", "reverie", "--preds", str(preds),
                 "--instr-id", "9_7_0", "--out", str(out)]) == 0
    assert pixels_near(picture(out), PATH_COLORS[0]) > 200


def _texts_outside(fig) -> list[str]:
    """Every visible text and legend of ``fig`` whose rendered bbox leaves the figure's bbox (after layout)."""
    from matplotlib.legend import Legend
    from matplotlib.text import Text

    fig.draw_without_rendering()
    renderer = fig.canvas.get_renderer()
    box = fig.bbox
    bad = []
    for artist in fig.findobj(lambda a: isinstance(a, (Text, Legend))):
        if not artist.get_visible() or (isinstance(artist, Text) and not artist.get_text()):
            continue
        bb = artist.get_window_extent(renderer)
        if bb.x0 < box.x0 - 0.5 or bb.x1 > box.x1 + 0.5 or bb.y0 < box.y0 - 0.5 or bb.y1 > box.y1 + 0.5:
            bad.append(f"{type(artist).__name__} {getattr(artist, 'get_text', lambda: '')()!r}: {bb.bounds}")
    return bad


@pytest.mark.parametrize("case", ["five-handles", "long-names", "long-instruction", "two-floors"])
def test_trajectory_legend_and_labels_lie_inside_the_figure(make_graph, case):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    from qad.viz.trajectory import trajectory_figure

    graph = make_graph(TWO_FLOORS, TWO_FLOOR_EDGES)
    ground = ["g0", "g1", "g2"]
    kwargs = {
        "five-handles": dict(paths={"teacher": ["g0", "g3", "g2"], "student": ["g0", "g1"]}, reference=ground,
                             instruction="walk " * 30),
        "long-names": dict(paths={"a model with a rather long descriptive name": ["g0", "g3", "g2"],
                                  "another model, also with a long name": ["g0", "g1"], "x": ["g0"]},
                           reference=ground, instruction="Turn left."),
        "long-instruction": dict(paths={"agent": ground}, reference=ground,
                                 instruction="Exit the bedroom, walk past the staircase and wait by the window. " * 8),
        "two-floors": dict(paths={"agent": UP_PATH, "lost": ["g0", "g3", "g2"]}, reference=UP_PATH,
                           instruction="Go up the stairs and stop by the far window. " * 4),
    }[case]
    fig = trajectory_figure(graph, **kwargs, title="r2r val_unseen 11_0 (scan house)")
    FigureCanvasAgg(fig)
    assert _texts_outside(fig) == []
    legend = fig.axes[-1].get_legend()
    assert legend is not None and len(legend.get_texts()) >= 3
    caption = [t for t in fig.axes[-1].texts if t.get_text()]
    renderer = fig.canvas.get_renderer()
    if caption:   # the instruction sits below the legend, not over it
        assert caption[0].get_window_extent(renderer).y1 <= legend.get_window_extent(renderer).y0 + 1.0


def test_the_unfixed_layout_would_be_caught(make_graph):
    """The bbox check itself: a legend of the old layout (three wide columns) leaves a 720-px-wide figure."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.lines import Line2D

    from qad.viz import figure

    fig = figure(6.0, 3.0)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.axis("off")
    handles = [Line2D([], [], label=f"route {k}: 12.3 m, stops 4.5 m from goal") for k in range(5)]
    ax.legend(handles=handles, loc="upper center", ncol=3, fontsize=8, frameon=False)
    assert _texts_outside(fig)
