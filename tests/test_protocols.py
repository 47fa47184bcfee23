"""Scoring protocols against the official evaluators' formulas, worked out by hand or re-implemented here.

Hand-built graph (metres; every node at z = 1.5)::

    s (0,0) -- a (5,0) -- g (10,0) -- p299 (12.99,0)     q (5,4) hangs off a (4 m);
                                  \\-- p300 (13,0)        p299, p300, p301 hang off g
                                   \\- p301 (10,3.01)

so d(g, p299) = 2.99, d(g, p300) = 3.00, d(g, p301) = 3.01 and d(s, g) = 10.
"""

from __future__ import annotations

import json
import math
import random
import subprocess
import sys
from pathlib import Path

import pytest

from qad.cli import main
from qad.data.annotations import Episode, load_episodes
from qad.data.graph import GraphStore
from qad.errors import DataError
from qad.eval.evaluator import evaluate, parse_predictions, submission_record
from qad.eval.metrics import score_episode

NODES = {"s": (0, 0), "a": (5, 0), "g": (10, 0), "q": (5, 4), "p299": (12.99, 0), "p300": (13, 0),
         "p301": (10, 3.01)}
EDGES = [("s", "a"), ("a", "g"), ("a", "q"), ("g", "p299"), ("g", "p300"), ("g", "p301")]


@pytest.fixture
def t_graph(make_graph):
    return make_graph(NODES, EDGES)


def episode(path, dataset="r2r", goals=None, obj_id=None, boxes=None):
    return Episode(instr_id="1_0", dataset=dataset, scan="toy", path=list(path), heading=0.0, instruction="go",
                   goals=list(goals or [path[-1]]), obj_id=obj_id, extras={"goal_boxes": boxes or {}})


# ---------------------------------------------------------------- R2R / RxR: eval.py, dtw.py, DUET
@pytest.mark.parametrize("stop, ne, official_sr, dtw_success", [("p299", 2.99, 1.0, 1.0), ("p300", 3.0, 0.0, 1.0),
                                                                 ("p301", 3.01, 0.0, 0.0)])
def test_stop_at_the_threshold(t_graph, stop, ne, official_sr, dtw_success):
    """eval.py: SR = NE < 3 (strict); dtw.py's sDTW: d(final, end) <= 3; DUET's sDTW: SR x nDTW."""
    traj = ["s", "a", "g", stop]
    official = score_episode(t_graph, episode(["s", "a", "g"]), traj)
    duet = score_episode(t_graph, episode(["s", "a", "g"]), traj, protocol="duet")
    tl = 10 + ne
    assert official["ne"] == pytest.approx(ne) and official["tl"] == pytest.approx(tl)
    assert (official["sr"], official["osr"]) == (official_sr, 1.0)        # it passed through the goal
    assert official["spl"] == pytest.approx(official_sr * 10 / tl)
    # DTW of [s, a, g, stop] against [s, a, g]: 0 + 0 + 0 + d(stop, g)
    ndtw = math.exp(-ne / (3 * 3))
    assert official["ndtw"] == pytest.approx(ndtw)
    assert official["sdtw"] == pytest.approx(dtw_success * ndtw)
    assert duet["sdtw"] == pytest.approx(official_sr * ndtw)
    assert duet["sr"] == official["sr"] and duet["spl"] == pytest.approx(official["spl"])   # L = sp on this path


def test_spl_on_a_reference_that_is_not_shortest(t_graph):
    """R4R/RxR-style reference s-a-q-a-g (18 m; shortest 10 m): eval.py weighs by sp, DUET by the path's length."""
    reference = ["s", "a", "q", "a", "g"]
    detour = ["s", "a", "q", "a", "g", "p299"]                          # TL = 20.99
    official = score_episode(t_graph, episode(reference, "rxr"), detour)
    duet = score_episode(t_graph, episode(reference, "rxr"), detour, protocol="duet")
    assert official["spl"] == pytest.approx(10 / 20.99)
    assert duet["spl"] == pytest.approx(18 / 20.99)
    direct = score_episode(t_graph, episode(reference, "rxr"), ["s", "a", "g"], protocol="duet")
    assert direct["spl"] == pytest.approx(18 / 18)                     # max(TL, L, 0.01) with TL = 10 < L


def test_turning_in_place_counts_in_dtw_as_in_the_reference_code(t_graph):
    """dtw.py runs on the raw list: a repeated g at the end costs d(g, g) = 0, a repeated q costs d(q, g) again."""
    ref = episode(["s", "a", "g"])
    still = score_episode(t_graph, ref, ["s", "a", "a", "g", "g"])
    assert still["ndtw"] == pytest.approx(1.0) and still["tl"] == pytest.approx(10.0)
    # [s, a, q, q, a, g]: q aligns with a (4 m) twice at best: DTW 8
    twice = score_episode(t_graph, ref, ["s", "a", "q", "q", "a", "g"])
    once = score_episode(t_graph, ref, ["s", "a", "q", "a", "g"])
    assert once["ndtw"] == pytest.approx(math.exp(-4 / 9))
    assert twice["ndtw"] == pytest.approx(math.exp(-8 / 9))
    assert twice["tl"] == once["tl"] == pytest.approx(18.0)


# ---------------------------------------------------------------- REVERIE: eval_release.py and DUET
def test_reverie_official_and_duet_by_hand(t_graph):
    """The object is seen from q and p300 only (the path's end g does not see it, as in 27 released train episodes)."""
    ep = episode(["s", "a", "g"], "reverie", goals=["q", "p300"], obj_id="7")
    at_end = score_episode(t_graph, ep, ["s", "a", "g"], pred_objid=7)
    assert (at_end["sr"], at_end["osr"], at_end["ne"]) == (0.0, 0.0, 0.0)  # NE to the path's end; SR by visibility
    # eval_release.py: RGSPL = RGS * sp / max(TL, sp), with no navigation-success factor
    assert (at_end["rgs"], at_end["rgspl"]) == (1.0, pytest.approx(1.0))
    seen = score_episode(t_graph, ep, ["s", "a", "q"], pred_objid="8")
    assert (seen["sr"], seen["osr"], seen["rgs"], seen["rgspl"]) == (1.0, 1.0, 0.0, 0.0)
    assert seen["ne"] == pytest.approx(9.0)                             # d(q, g) = 4 + 5
    assert seen["spl"] == pytest.approx(10 / max(9, 10))               # sp = d(s, g) = 10, TL = 9
    far = score_episode(t_graph, ep, ["s", "a", "g", "p300"], pred_objid="7")
    assert far["spl"] == pytest.approx(10 / 13) and far["rgspl"] == pytest.approx(10 / 13)
    passed = score_episode(t_graph, ep, ["s", "a", "q", "a"], pred_objid=None)
    assert (passed["sr"], passed["osr"], passed["rgs"]) == (0.0, 1.0, 0.0)


def test_reverie_duet_weighs_by_the_reference_length(t_graph):
    ep = episode(["s", "a", "q", "a", "g"], "reverie", goals=["g"], obj_id="7")   # reference 18 m, sp 10 m
    traj = ["s", "a", "q", "a", "g", "p299", "g"]                                  # TL 23.98
    official = score_episode(t_graph, ep, traj, pred_objid="7")
    duet = score_episode(t_graph, ep, traj, pred_objid="7", protocol="duet")
    assert official["spl"] == pytest.approx(10 / 23.98) and official["rgspl"] == pytest.approx(10 / 23.98)
    assert duet["spl"] == pytest.approx(18 / 23.98) and duet["rgspl"] == pytest.approx(18 / 23.98)


# ---------------------------------------------------------------- SOON: the release's eval.py (DUET alike)
BOX = ((0.2, 0.6), (0.3, 0.6), (0.3, 0.4), (0.2, 0.4))   # left_top, right_top, right_bottom, left_bottom


@pytest.mark.parametrize("protocol", ["official", "duet"])
def test_soon_by_hand(t_graph, protocol):
    ep = episode(["s", "a", "g"], "soon", goals=["p301", "q"], boxes={"p301": BOX, "q": BOX})

    def score(traj, direction=None):
        return score_episode(t_graph, ep, traj, obj_direction=direction, protocol=protocol)

    plain = score(["s", "a", "g"], (0.25, 0.5))   # ends at the path's end, which is no box viewpoint
    assert (plain["ne"], plain["sr"], plain["osr"], plain["spl"], plain["rgs"]) == (0.0, 1.0, 1.0, 1.0, 0.0)
    # ending at a box viewpoint makes it the goal (NE 0); OSR keeps the release's rule: the trajectory viewpoint
    # nearest the path's end (g), measured to that goal: d(g, p301) = 3.01 -> OSR 0 beside SR 1
    boxed = score(["s", "a", "g", "p301"], (0.25, 0.5))
    assert (boxed["ne"], boxed["sr"], boxed["osr"], boxed["rgs"]) == (0.0, 1.0, 0.0, 1.0)
    assert boxed["spl"] == pytest.approx(1.0) and boxed["rgspl"] == pytest.approx(1.0)   # sp = d(s, p301) = TL
    q = score(["s", "a", "q"], (0.25, 0.5))        # nearest to g among s, a, q is a; d(a, q) = 4 -> OSR 0
    assert (q["sr"], q["osr"], q["rgs"]) == (1.0, 0.0, 1.0) and q["spl"] == pytest.approx(1.0)
    assert score(["s", "a", "q"], (0.2, 0.5))["rgs"] == 0.0     # on the box's edge: shapely's contains excludes it
    assert score(["s", "a", "q"], (0.35, 0.5))["rgs"] == 0.0    # outside
    assert score(["s", "a", "q"])["rgs"] == 0.0                 # no direction predicted
    detour = score(["s", "a", "g", "a", "q"], (0.25, 0.5))       # TL 19, sp = d(s, q) = 9
    assert detour["spl"] == pytest.approx(9 / 19) and detour["rgspl"] == pytest.approx(9 / 19)


# ---------------------------------------------------------------- prediction files in every released form
def _reverie_predictions(tiny_root, **fields):
    episodes = load_episodes(tiny_root, "reverie", "val_unseen", GraphStore(tiny_root))
    records = [{"instr_id": ep.instr_id, "trajectory": [[vp, 0.0, 0.0] for vp in ep.path], **fields}
               for ep in episodes]
    return episodes, records


@pytest.mark.parametrize("key, value", [("predObjId", "int"), ("pred_objid", "str"), ("pred_objid", "int")])
def test_reverie_object_keys(tiny_root, key, value):
    episodes, records = _reverie_predictions(tiny_root)
    for rec, ep in zip(records, episodes):
        rec[key] = int(ep.obj_id) if value == "int" else ep.obj_id
    result = evaluate(GraphStore(tiny_root), episodes, parse_predictions(records))
    assert result["summary"]["rgs"] == pytest.approx(100.0) and result["warnings"] == []


@pytest.mark.parametrize("bad", [[7], 7.0, True, {"id": 7}])
def test_reverie_object_of_the_wrong_type_is_refused(tiny_root, bad):
    _, records = _reverie_predictions(tiny_root, pred_objid=bad)
    with pytest.raises(DataError, match=r"\[9_7_0\]: pred_objid must be an integer or a string"):
        parse_predictions(records, "preds.json")


def test_reverie_keys_that_disagree_are_refused(tiny_root):
    _, records = _reverie_predictions(tiny_root, pred_objid="7", predObjId=8)
    with pytest.raises(DataError, match="disagree"):
        parse_predictions(records, "preds.json")


def test_missing_object_predictions_are_counted_and_warned(tiny_root, capsys):
    episodes, records = _reverie_predictions(tiny_root)
    for rec in records[:2]:
        rec["predObjId"] = int(episodes[0].obj_id)
    records[2]["pred_objid"] = None
    result = evaluate(GraphStore(tiny_root), episodes, parse_predictions(records, "p.json"))
    n = len(records)
    assert result["summary"]["no_object_prediction"] == n - 2
    assert result["warnings"] == [f"p.json: {n - 2} of {n} records (e.g. {records[2]['instr_id']}) have no object "
                                  "prediction (predObjId / pred_objid): their RGS and RGSPL count as misses"]
    assert result["summary"]["rgs"] == pytest.approx(100 * 2 / n)
    preds = tiny_root / "p.json"
    preds.write_text(json.dumps(records))
    assert main(["evaluate", "--data-root", str(tiny_root), "--dataset", "reverie", "--preds", str(preds)]) == 0
    err = capsys.readouterr().err
    assert err.count("qad: warning:") == 1 and f"{n - 2} of {n} records" in err


def test_duet_segments_goat_steps_and_bare_ids_read_alike(tiny_root):
    episodes = load_episodes(tiny_root, "r2r", "val_unseen", GraphStore(tiny_root))
    forms = {
        "simulator": lambda p: [[vp, 0.1, 0.0] for vp in p],
        "goat": lambda p: [[vp] for vp in p],
        "duet": lambda p: [[p[0]], list(p[1:])],
        "ids": lambda p: list(p),
    }
    summaries = {}
    for name, form in forms.items():
        records = [{"instr_id": ep.instr_id, "trajectory": form(ep.path + [ep.path[0]])} for ep in episodes]
        summaries[name] = evaluate(GraphStore(tiny_root), episodes, parse_predictions(records))["summary"]
    assert summaries["simulator"]["sr"] == 0.0 and summaries["simulator"]["tl"] > 0
    assert all(s == summaries["simulator"] for s in summaries.values())


def test_soon_release_trajectory_form_round_trips(tiny_root):
    record = {"instr_id": "3_0", "trajectory": [["b0", 0.0, 0.0], ["b1", 0.5, 0.0]], "pred_objid": "3",
              "obj_heading": 0.25, "obj_elevation": 0.5}
    written = submission_record(record, "soon")
    assert written["trajectory"] == {"path": record["trajectory"], "obj_heading": [0.25], "obj_elevation": [0.5]}
    pred = parse_predictions([written])["3_0"]
    assert pred.viewpoints == ["b0", "b1"] and pred.obj_direction == (0.25, 0.5) and pred.pred_objid == "3"
    leaderboard = submission_record({"instr_id": "9_7_0", "trajectory": [["a0", 0, 0]], "pred_objid": "7"}, "reverie")
    assert leaderboard["predObjId"] == 7 and leaderboard["pred_objid"] == "7"


def test_evaluate_protocol_flag_and_closed_pipe(tiny_root):
    episodes = load_episodes(tiny_root, "r2r", "val_unseen", GraphStore(tiny_root))
    preds = tiny_root / "walk.json"
    preds.write_text(json.dumps([{"instr_id": ep.instr_id, "trajectory": [[vp, 0, 0] for vp in ep.path]}
                                 for ep in episodes]))
    cmd = [sys.executable, "-m", "qad", "evaluate", "--data-root", str(tiny_root), "--preds", str(preds),
           "--protocol", "duet"]
    shown = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert shown.returncode == 0 and "duet protocol" in shown.stdout
    # a reader that leaves at once: qad ends quietly with 0, no traceback
    piped = subprocess.run(["bash", "-c", " ".join(f"'{c}'" for c in cmd) + " | true; exit ${PIPESTATUS[0]}"],
                           capture_output=True, text=True, timeout=120)
    assert piped.returncode == 0 and "Traceback" not in piped.stderr and "BrokenPipe" not in piped.stderr


# ---------------------------------------------------------------- REVERIE release files: per-episode agreement
def _official_reverie(root: Path, split: str, trajectories: dict[str, list[str]], pred: dict[str, str]):
    """eval_release.py's rules, re-implemented from its description over the raw files (networkx distances)."""
    import networkx as nx

    visible: dict[str, set[str]] = {}
    for f in (root / "REVERIE" / "BBox").glob("*.json"):
        for vp, objs in json.loads(f.read_text()).items():
            scan = f.name.split("_")[0]
            for obj, rec in objs.items():
                if rec["visible_pos"]:
                    visible.setdefault(f"{scan}_{obj}", set()).add(vp)
    items = {item["id"]: item for item in json.loads((root / "REVERIE" / f"REVERIE_{split}.json").read_text())}
    dists = {}
    out = {}
    for instr_id, path in trajectories.items():
        gt = items[instr_id.rsplit("_", 1)[0]]
        scan = gt["scan"]
        if scan not in dists:
            conn = json.loads((root / "connectivity" / f"{scan}_connectivity.json").read_text())
            graph = nx.Graph()
            for item in conn:
                if item["included"]:
                    for j, linked in enumerate(item["unobstructed"]):
                        if linked and conn[j]["included"]:
                            p, r = item["pose"], conn[j]["pose"]
                            graph.add_edge(item["image_id"], conn[j]["image_id"],
                                           weight=math.dist((p[3], p[7], p[11]), (r[3], r[7], r[11])))
            dists[scan] = dict(nx.all_pairs_dijkstra_path_length(graph))
        d = dists[scan]
        goals = visible[f"{scan}_{gt['objId']}"]
        tl = sum(d[x][y] for x, y in zip(path, path[1:]))
        sp = d[gt["path"][0]][gt["path"][-1]]
        sr = float(path[-1] in goals)
        rgs = float(str(gt["objId"]) == str(pred[instr_id]))
        out[instr_id] = {"sr": sr, "osr": float(any(v in goals for v in path)), "tl": tl,
                         "spl": sr * sp / max(tl, sp), "rgs": rgs, "rgspl": rgs * sp / max(tl, sp)}
    return out


@pytest.mark.shared
def test_reverie_release_agrees_with_eval_release_per_episode(shared_data):
    graphs = GraphStore(shared_data)
    episodes = load_episodes(shared_data, "reverie", "val_unseen", graphs)
    rng = random.Random(0)
    walks, objects = {}, {}
    for ep in episodes[::7]:   # every 7th episode: all houses of the split, a few seconds
        g = graphs[ep.scan]
        if rng.random() < 0.5:
            walk = list(ep.path)
        else:
            walk = [ep.start]
            for _ in range(rng.randint(1, 8)):
                walk.append(rng.choice([c.viewpoint for c in g.candidates(walk[-1])]))
        walks[ep.instr_id] = walk
        objects[ep.instr_id] = rng.choice([ep.obj_id, "0"])
    records = [{"instr_id": i, "trajectory": [[vp, 0.0, 0.0] for vp in w], "predObjId": int(objects[i])}
               for i, w in walks.items()]
    ours = evaluate(graphs, episodes, parse_predictions(records), only_present=True)["per_episode"]
    theirs = _official_reverie(shared_data, "val_unseen", walks, objects)
    assert len(ours) == len(theirs) > 300
    for row in ours:
        ref = theirs[row["instr_id"]]
        assert {k: row[k] for k in ref} == pytest.approx(ref, abs=1e-6), row["instr_id"]
    assert 0 < sum(r["sr"] for r in ours) < len(ours)     # both outcomes occur
