"""Metrics, the submission evaluator, baselines and the ``qad evaluate`` / ``qad baseline`` commands."""

from __future__ import annotations

import heapq
import json
import math
from pathlib import Path

import pytest

from qad.cli import main
from qad.data.annotations import Episode, load_episodes
from qad.data.graph import GraphStore
from qad.errors import ConfigError, DataError
from qad.eval.baselines import baseline_prediction, random_route, run_baseline
from qad.eval.evaluator import evaluate, load_predictions, parse_predictions, write_predictions
from qad.eval.metrics import cls, ndtw, outcome, score_episode, summarize, summarize_outcomes

# A line n0 - n1 - n2 - n3 (2 m apart) with a branch m, 3 m off n1.
LINE_NODES = {"n0": (0, 0), "n1": (2, 0), "n2": (4, 0), "n3": (6, 0), "m": (2, 3)}
LINE_EDGES = [("n0", "n1"), ("n1", "n2"), ("n2", "n3"), ("n1", "m")]
REFERENCE = ["n0", "n1", "n2", "n3"]


@pytest.fixture
def line(make_graph):
    return make_graph(LINE_NODES, LINE_EDGES)


def r2r_episode(path, goals=None, dataset="r2r", obj_id=None):
    return Episode(instr_id="1_0", dataset=dataset, scan="toy", path=list(path), heading=0.0, instruction="go",
                   goals=list(goals or [path[-1]]), obj_id=obj_id)


# ---------------------------------------------------------------- hand-computed metrics on the toy line
def test_failed_detour_metrics_by_hand(line):
    scores = score_episode(line, r2r_episode(REFERENCE), ["n0", "n1", "m"])
    assert scores["tl"] == pytest.approx(5.0)
    assert scores["ne"] == pytest.approx(7.0)
    assert (scores["sr"], scores["osr"], scores["spl"], scores["sdtw"]) == (0.0, 0.0, 0.0, 0.0)
    # DTW table over R x P: the cheapest warping costs 0 + 0 + 3 + 2 + 4 = 9.
    assert scores["ndtw"] == pytest.approx(math.exp(-9 / 12))
    coverage = (1 + 1 + math.exp(-2 / 3) + math.exp(-4 / 3)) / 4
    expected = 6 * coverage
    assert scores["cls"] == pytest.approx(coverage * expected / (expected + abs(expected - 5)))


def _dtw_by_formula(graph, prediction, reference):
    """DTW written from its definition (Ilharco et al.): cumulative cost over the raw lists."""
    table = {(0, 0): 0.0}
    for i in range(1, len(prediction) + 1):
        for j in range(1, len(reference) + 1):
            best = min(table.get((i - 1, j), math.inf), table.get((i, j - 1), math.inf),
                       table.get((i - 1, j - 1), math.inf))
            table[i, j] = graph.distance(prediction[i - 1], reference[j - 1]) + best
    return table[len(prediction), len(reference)]


def test_turning_in_place_changes_only_the_dtw_terms(line):
    plain = score_episode(line, r2r_episode(REFERENCE), ["n0", "n1", "m"])
    turns = ["n0", "n0", "n1", "n1", "n1", "m", "m"]
    turning = score_episode(line, r2r_episode(REFERENCE), turns)
    assert {k: v for k, v in turning.items() if k not in ("ndtw", "sdtw")} == \
        pytest.approx({k: v for k, v in plain.items() if k not in ("ndtw", "sdtw")})
    # the reference dtw.py runs on the raw list: each repeat of m adds its cost again
    assert turning["ndtw"] == pytest.approx(math.exp(-_dtw_by_formula(line, turns, REFERENCE) / 12))
    assert turning["ndtw"] < plain["ndtw"]


def test_successful_detour_metrics_by_hand(line):
    scores = score_episode(line, r2r_episode(REFERENCE), ["n0", "n1", "m", "n1", "n2", "n3"])
    assert scores["tl"] == pytest.approx(12.0)
    assert (scores["ne"], scores["sr"], scores["osr"]) == (0.0, 1.0, 1.0)
    assert scores["spl"] == pytest.approx(6 / 12)
    assert scores["ndtw"] == pytest.approx(math.exp(-3 / 12))  # only m is off the reference, 3 m from n1
    assert scores["sdtw"] == pytest.approx(scores["ndtw"])
    assert scores["cls"] == pytest.approx(1.0 * 6 / (6 + 6))


def test_stopping_within_three_metres_is_success_with_official_spl(line):
    scores = score_episode(line, r2r_episode(REFERENCE), ["n0", "n1", "n2"])
    assert (scores["ne"], scores["sr"]) == (pytest.approx(2.0), 1.0)
    assert scores["spl"] == pytest.approx(1.0)  # 6 / max(4, 6): SPL uses d(start, goal), not TL alone


def test_stop_agent_by_hand(line):
    scores = score_episode(line, r2r_episode(REFERENCE), ["n0"])
    assert (scores["tl"], scores["ne"], scores["sr"]) == (0.0, pytest.approx(6.0), 0.0)
    assert scores["ndtw"] == pytest.approx(math.exp(-(0 + 2 + 4 + 6) / 12))
    coverage = (1 + math.exp(-2 / 3) + math.exp(-4 / 3) + math.exp(-2)) / 4
    assert scores["cls"] == pytest.approx(coverage * 0.5)
    assert ndtw(line, ["n0"], REFERENCE) == pytest.approx(scores["ndtw"])
    assert cls(line, REFERENCE, REFERENCE) == pytest.approx(1.0)


def test_success_threshold_is_strict(make_graph):
    graph = make_graph({"s": (0, 0), "g": (3, 0)}, [("s", "g")])
    assert score_episode(graph, r2r_episode(["s", "g"]), ["s"])["sr"] == 0.0
    assert score_episode(graph, r2r_episode(["s", "g"]), ["s", "g"])["sr"] == 1.0


@pytest.mark.parametrize("trajectory, kind, followed, departure", [
    (["n0", "n1", "n2", "n3"], "success", 4, None),                         # 3 moves and the stop
    (["n0", "n1", "n2", "n3", "n2", "n1"], "passed the goal", 3, "no stop at the end"),   # ends 4 m away
    (["n0", "n0", "n1"], "stopped short", 1, "stopped early"),              # stopped at decision 2 (t = 1)
    (["n0"], "stopped short", 0, "stopped early"),
    (["n0", "n1", "m"], "left the path", 1, "wrong move"),
    (["n0", "n1", "m", "n1", "n2", "n3"], "success", 1, "wrong move"),      # a detour departs even if it returns
])
def test_outcomes_by_hand(line, trajectory, kind, followed, departure):
    episode = r2r_episode(REFERENCE)
    result = outcome(line, episode, trajectory, score_episode(line, episode, trajectory))
    assert result == {"outcome": kind, "followed": followed, "departure": departure}


def test_outcome_summary_counts_episodes_and_departures():
    outcomes = [{"outcome": "success", "followed": 3, "departure": None},
                {"outcome": "left the path", "followed": 0, "departure": "wrong move"},
                {"outcome": "left the path", "followed": 1, "departure": "wrong move"},
                {"outcome": "stopped short", "followed": 1, "departure": "stopped early"}]
    summary = summarize_outcomes(outcomes, [3, 3, 4, 2])
    assert summary["success"] == 25.0 and summary["left the path"] == 50.0 and summary["passed the goal"] == 0.0
    # decision 0: all 4 reached it, 1 departed; decision 1: 3 reached (the 2-viewpoint one stops here), 2 departed
    assert summary["departures"][0] == [4, 25.0]
    assert summary["departures"][1] == [3, pytest.approx(200 / 3)]
    assert summary["departures"][2] == [1, 0.0] and summary["departures"][3] == [0, 0.0]
    assert summary["departure_kinds"] == {"wrong move": 50.0, "stopped early": 25.0, "no stop at the end": 0.0}


def test_summarize_reports_rates_times_100():
    summary = summarize([{"tl": 2.0, "ne": 1.0, "sr": 1.0, "osr": 1.0, "spl": 0.5, "ndtw": 0.5, "sdtw": 0.5,
                          "cls": 0.25},
                         {"tl": 4.0, "ne": 5.0, "sr": 0.0, "osr": 1.0, "spl": 0.0, "ndtw": 0.1, "sdtw": 0.0,
                          "cls": 0.75}])
    assert summary.pop("protocol") == "official"
    assert summary == pytest.approx({"tl": 3.0, "ne": 3.0, "sr": 50.0, "osr": 100.0, "spl": 25.0, "ndtw": 30.0,
                                     "sdtw": 25.0, "cls": 50.0, "num_episodes": 2})


# ---------------------------------------------------------------- REVERIE goal sets and grounding
def test_reverie_goal_set_success_and_grounding(line):
    episode = r2r_episode(["n0", "n1", "n2"], goals=["n2", "m"], dataset="reverie", obj_id="7")
    reached = score_episode(line, episode, ["n0", "n1", "m"], pred_objid=7)
    assert (reached["sr"], reached["osr"], reached["rgs"]) == (1.0, 1.0, 1.0)
    assert reached["spl"] == pytest.approx(4 / 5)  # d(start, nearest goal) = 4, TL = 5
    assert reached["rgspl"] == pytest.approx(4 / 5)
    near = score_episode(line, episode, ["n0", "n1"], pred_objid="8")
    assert near["ne"] == pytest.approx(2.0)
    assert (near["sr"], near["osr"], near["rgs"], near["rgspl"]) == (0.0, 0.0, 0.0, 0.0)  # no 3 m threshold
    passed = score_episode(line, episode, ["n0", "n1", "m", "n1"])
    assert (passed["sr"], passed["osr"], passed["rgs"]) == (0.0, 1.0, 0.0)


def test_reverie_evaluation_on_tiny_root(tiny_root):
    graphs = GraphStore(tiny_root)
    episodes = load_episodes(tiny_root, "reverie", "val_unseen", graphs)
    first = next(ep for ep in episodes if ep.scan == "scanA")
    assert sorted(first.goals) == ["a2", "a3"]
    preds = parse_predictions([
        {"instr_id": ep.instr_id, "trajectory": [[vp, 0.0, 0.0] for vp in ep.path[:2]], "pred_objid": ep.obj_id}
        for ep in episodes if ep.scan == "scanB"
    ] + [{"instr_id": ep.instr_id, "trajectory": [[vp, 0.0, 0.0] for vp in ["a0", "a1", "a4", "a3"]],
          "pred_objid": 99} for ep in episodes if ep.scan == "scanA"], "mem.json")
    result = evaluate(graphs, episodes, preds)
    by_scan = {ep.instr_id: ep.scan for ep in episodes}
    for row in result["per_episode"]:
        assert row["sr"] == 1.0
        assert row["rgs"] == (1.0 if by_scan[row["instr_id"]] == "scanB" else 0.0)
    assert result["summary"]["sr"] == pytest.approx(100.0)
    assert result["summary"]["rgs"] == pytest.approx(50.0)


# ---------------------------------------------------------------- evaluator rejections
@pytest.fixture
def train_case(tiny_root, tmp_path):
    """(graphs, episodes, records, write) on the tiny train split, records from the stop agent."""
    graphs = GraphStore(tiny_root)
    episodes = load_episodes(tiny_root, "r2r", "train", graphs)
    records = run_baseline("stop", graphs, episodes)

    def write(recs) -> Path:
        path = tmp_path / "preds.json"
        path.write_text(json.dumps(recs))
        return path

    return graphs, episodes, records, write


def _rejected(train_case, mutate, expect_record, match):
    graphs, episodes, records, write = train_case
    records = json.loads(json.dumps(records))
    mutate(records)
    path = write(records)
    with pytest.raises(DataError, match=match) as info:
        evaluate(graphs, episodes, load_predictions(path))
    assert info.value.path == str(path)
    assert info.value.record == expect_record
    assert str(path) in str(info.value) and expect_record in str(info.value)


def test_rejects_jump(train_case):
    def jump(recs):  # 1_0 starts at a0; a1 and a3 are not linked
        recs[0]["trajectory"] += [["a1", 0.0, 0.0], ["a1", 1.0, 0.0], ["a3", 0.0, 0.0]]
    _rejected(train_case, jump, "1_0", "non-adjacent a1 and a3")


def test_rejects_wrong_start(train_case):
    def restart(recs):
        recs[1]["trajectory"] = [["a1", 0.0, 0.0], ["a0", 0.0, 0.0]]
    _rejected(train_case, restart, "1_1", "not at the episode start a0")


@pytest.mark.parametrize("viewpoint", ["zz", "a5"])  # a5 exists in the file but is not included
def test_rejects_unknown_viewpoint(train_case, viewpoint):
    def stray(recs):
        recs[2]["trajectory"].append([viewpoint, 0.0, 0.0])
    _rejected(train_case, stray, "1_2", f"viewpoint {viewpoint} is not in scan scanA")


@pytest.mark.parametrize("step", [["a0", "east", 0.0], ["a0", 0.0], [3, 0.0, 0.0], ["a0", float("nan"), 0.0]])
def test_rejects_malformed_step(train_case, step):
    def bad(recs):
        recs[3]["trajectory"].append(step)
    _rejected(train_case, bad, "2_0", "not \\[viewpoint, heading, elevation\\]")


def test_rejects_malformed_entries(train_case):
    _rejected(train_case, lambda recs: recs[4].pop("trajectory"), "2_1", "non-empty list")
    _rejected(train_case, lambda recs: recs[4].update(trajectory=[]), "2_1", "non-empty list")
    _rejected(train_case, lambda recs: recs[5].pop("instr_id"), "#5", "no string instr_id")


def test_rejects_missing_duplicate_and_unknown_ids(train_case):
    _rejected(train_case, lambda recs: recs.pop(6), "3_0", "no prediction for 1 episode")
    _rejected(train_case, lambda recs: recs.append(dict(recs[7])), "3_1", "duplicate instr_id")
    _rejected(train_case, lambda recs: recs.append({**recs[0], "instr_id": "99_0"}), "99_0", "not an episode")


def test_only_present_scores_a_subset(train_case):
    graphs, episodes, records, write = train_case
    result = evaluate(graphs, episodes, load_predictions(write(records[:4])), only_present=True)
    assert [row["instr_id"] for row in result["per_episode"]] == ["1_0", "1_1", "1_2", "2_0"]
    assert result["summary"]["num_episodes"] == 4


def test_test_split_is_refused(tiny_root, tmp_path):
    graphs = GraphStore(tiny_root)
    episodes = load_episodes(tiny_root, "r2r", "test", graphs)
    path = tmp_path / "test_preds.json"
    write_predictions(path, run_baseline("stop", graphs, episodes))
    with pytest.raises(ConfigError, match="test split"):
        evaluate(graphs, episodes, path)
    with pytest.raises(ConfigError, match="no goal"):
        run_baseline("shortest", graphs, episodes)


# ---------------------------------------------------------------- baselines
def test_shortest_baseline_headings_follow_travel(tiny_root):
    graphs = GraphStore(tiny_root)
    episode = next(ep for ep in load_episodes(tiny_root, "r2r", "train", graphs) if ep.path_id == "3")
    traj = baseline_prediction("shortest", graphs["scanA"], episode)["trajectory"]
    assert [step[0] for step in traj] == ["a0", "a1", "a2", "a3"]
    assert traj[0][1] == episode.heading
    assert [step[1] for step in traj[1:]] == pytest.approx([math.pi / 2, math.pi / 2, 0.0])
    assert all(step[2] == 0.0 for step in traj)


def test_random_walk_rules(tiny_root):
    graphs = GraphStore(tiny_root)
    graph = graphs["scanA"]
    lengths = set()
    for seed in range(40):
        for ep in load_episodes(tiny_root, "r2r", "train", graphs):
            route = random_route(graph, ep, seed)
            assert route[0] == ep.start and graph.is_edge(route[0], route[1])
            lengths.add(len(route) - 1)
            for prev, here, nxt in zip(route, route[1:], route[2:]):
                assert graph.is_edge(here, nxt)
                assert nxt != prev or graph.neighbors(here) == [prev]
    assert lengths == {3, 4, 5, 6, 7}
    ep = load_episodes(tiny_root, "r2r", "train", graphs)[0]
    assert random_route(graph, ep, 5) == random_route(graph, ep, 5)


# ---------------------------------------------------------------- the CLI
def test_cli_baseline_then_evaluate(tiny_root, tmp_path, capsys):
    preds, out = tmp_path / "shortest.json", tmp_path / "scores.json"
    root = str(tiny_root)
    assert main(["baseline", "--agent", "shortest", "--data-root", root, "--split", "val_unseen",
                 "--out", str(preds)]) == 0
    assert main(["evaluate", "--data-root", root, "--split", "val_unseen", "--preds", str(preds),
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "TL" in printed and "CLS" in printed and "RGS" not in printed
    result = json.loads(out.read_text())
    assert result["summary"]["num_episodes"] == 9
    assert result["summary"]["sr"] == pytest.approx(100.0) and result["summary"]["spl"] == pytest.approx(100.0)
    assert {row["instr_id"] for row in result["per_episode"]} == {f"{p}_{k}" for p in (5, 6, 7) for k in range(3)}


@pytest.mark.parametrize("content", ["[{not json", '[{"instr_id": "5_0", "trajectory": [["b0", 0.0]]}]', "{}"])
def test_cli_malformed_predictions_exit_2_one_line(tiny_root, tmp_path, capsys, content):
    preds = tmp_path / "bad.json"
    preds.write_text(content)
    out = tmp_path / "scores.json"
    code = main(["evaluate", "--data-root", str(tiny_root), "--split", "val_unseen", "--preds", str(preds),
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and str(preds) in err
    assert not out.exists()


# ---------------------------------------------------------------- an independent official R2R evaluator
class ReferenceR2R:
    """The Matterport3D simulator's tasks/R2R/eval.py algorithm, on graphs read here with plain Dijkstra."""

    def __init__(self, data_root: Path):
        self.root = data_root
        self.edges: dict[str, dict[str, dict[str, float]]] = {}
        self.memo: dict[tuple[str, str], dict[str, float]] = {}

    def graph(self, scan):
        if scan not in self.edges:
            data = json.loads((self.root / "connectivity" / f"{scan}_connectivity.json").read_text())
            pos = {d["image_id"]: (d["pose"][3], d["pose"][7], d["pose"][11]) for d in data}
            adj = {d["image_id"]: {} for d in data if d["included"]}
            for d in data:
                if d["included"]:
                    for j, conn in enumerate(d["unobstructed"]):
                        if conn and data[j]["included"]:
                            a, b = d["image_id"], data[j]["image_id"]
                            adj[a][b] = adj[b][a] = math.dist(pos[a], pos[b])
            self.edges[scan] = adj
        return self.edges[scan]

    def distances(self, scan, source):
        key = (scan, source)
        if key not in self.memo:
            adj, best, heap = self.graph(scan), {}, [(0.0, source)]
            while heap:
                d, node = heapq.heappop(heap)
                if node in best:
                    continue
                best[node] = d
                for nxt, w in adj[node].items():
                    if nxt not in best:
                        heapq.heappush(heap, (d + w, nxt))
            self.memo[key] = best
        return self.memo[key]

    def score(self, gt, path):
        scan, start, goal = gt["scan"], gt["path"][0], gt["path"][-1]
        assert path[0] == start
        to_goal = self.distances(scan, goal)
        length = 0.0
        for prev, curr in zip(path, path[1:]):
            if prev != curr:
                assert curr in self.graph(scan)[prev], "official eval: non-adjacent move"
            length += self.distances(scan, prev)[curr]
        nav_error = to_goal[path[-1]]
        oracle_error = min(to_goal[vp] for vp in path)
        shortest = to_goal[start]
        success = nav_error < 3.0
        return {"ne": nav_error, "tl": length, "sr": float(success), "osr": float(oracle_error < 3.0),
                "spl": shortest / max(shortest, length) if success else 0.0}


def _compare_random_baseline_with_reference(root: Path, split: str, tmp_path: Path) -> dict:
    preds = tmp_path / f"random_{split}.json"
    assert main(["baseline", "--agent", "random", "--data-root", str(root), "--split", split, "--seed", "7",
                 "--out", str(preds)]) == 0
    graphs = GraphStore(root)
    result = evaluate(graphs, load_episodes(root, "r2r", split, graphs), load_predictions(preds))
    gts = {str(item["path_id"]): item for item in json.loads((root / "R2R" / f"R2R_{split}.json").read_text())}
    reference = ReferenceR2R(root)
    submitted = {item["instr_id"]: [step[0] for step in item["trajectory"]] for item in json.loads(preds.read_text())}
    ref_rows = {iid: reference.score(gts[iid.rsplit("_", 1)[0]], path) for iid, path in submitted.items()}
    assert len(ref_rows) == len(result["per_episode"])
    for row in result["per_episode"]:
        for key, value in ref_rows[row["instr_id"]].items():
            assert row[key] == pytest.approx(value, abs=1e-6), (row["instr_id"], key)
    summary = result["summary"]
    for key in ("ne", "tl", "sr", "osr", "spl"):
        mean = sum(r[key] for r in ref_rows.values()) / len(ref_rows)
        assert summary[key] == pytest.approx(mean * (100 if key in ("sr", "osr", "spl") else 1), abs=1e-6)
    return summary


def test_random_baseline_matches_official_algorithm_tiny(tiny_root, tmp_path, capsys):
    _compare_random_baseline_with_reference(tiny_root, "train", tmp_path)
    _compare_random_baseline_with_reference(tiny_root, "val_unseen", tmp_path)


def test_random_baseline_matches_official_algorithm_shared(shared_data, tmp_path, capsys):
    summary = _compare_random_baseline_with_reference(shared_data, "val_unseen", tmp_path)
    assert 0 < summary["sr"] < 50  # a random walk sometimes ends near the goal, mostly not


def test_shortest_agents_score_perfectly_on_shared_data(shared_data, tmp_path):
    graphs = GraphStore(shared_data)
    episodes = load_episodes(shared_data, "r2r", "val_unseen", graphs)
    released = evaluate(graphs, episodes, shared_data / "R2R" / "val_unseen_shortest_agent.json")["summary"]
    ours = tmp_path / "shortest.json"
    write_predictions(ours, run_baseline("shortest", graphs, episodes))
    baseline = evaluate(graphs, episodes, ours)["summary"]
    for summary in (released, baseline):
        assert summary["num_episodes"] == 2349
        assert summary["sr"] == pytest.approx(100.0) and summary["spl"] == pytest.approx(100.0)
        assert summary["ne"] == pytest.approx(0.0)
    assert baseline["tl"] == pytest.approx(released["tl"])


def test_cli_oracle_random_object_baseline_grounds_at_chance(tiny_root, tmp_path):
    from qad.data.objects import BBoxIndex

    # two distractors beside the target at every goal viewpoint: chance is 1 in 3, not 1 in 1
    for scan, vp in (("scanA", "a2"), ("scanA", "a3"), ("scanB", "b1"), ("scanB", "b2")):
        bbox = tiny_root / "REVERIE" / "BBox" / f"{scan}_{vp}.json"
        boxes = json.loads(bbox.read_text())
        for obj_id, name in (("21", "wooden#chair"), ("22", "floor#lamp")):
            boxes[vp][obj_id] = {"name": name, "visible_pos": [20], "bbox2d": [[300, 200, 50, 80]]}
        bbox.write_text(json.dumps(boxes))
    root = str(tiny_root)
    boxes = BBoxIndex(tiny_root)
    graphs = GraphStore(tiny_root)
    episodes = {ep.instr_id: ep for ep in load_episodes(tiny_root, "reverie", "val_unseen", graphs)}
    hits = picks = 0
    picked: set[str] = set()
    chance = []
    for seed in ("0", "1", "2"):
        preds, out = tmp_path / f"oracle{seed}.json", tmp_path / f"scores{seed}.json"
        assert main(["baseline", "--agent", "oracle-random-object", "--data-root", root, "--dataset", "reverie",
                     "--split", "val_unseen", "--seed", seed, "--out", str(preds)]) == 0
        assert main(["evaluate", "--data-root", root, "--dataset", "reverie", "--split", "val_unseen",
                     "--preds", str(preds), "--out", str(out)]) == 0
        summary = json.loads(out.read_text())["summary"]
        assert summary["sr"] == pytest.approx(100.0)
        records = json.loads(preds.read_text())
        assert len(records) == len(episodes) == 6
        seed_hits = 0
        for rec in records:
            ep = episodes[rec["instr_id"]]
            around = set(boxes.object_ids(ep.scan, rec["trajectory"][-1][0]))
            assert around == {ep.obj_id, "21", "22"}              # the stop viewpoint shows all three
            assert rec["pred_objid"] in around                    # a real object at the stop viewpoint
            chance.append(1 / len(around))
            picked.add(rec["pred_objid"])
            seed_hits += rec["pred_objid"] == ep.obj_id
        assert summary["rgs"] == pytest.approx(100.0 * seed_hits / len(records))
        hits, picks = hits + seed_hits, picks + len(records)
    assert sum(chance) / len(chance) == pytest.approx(1 / 3)
    # 18 uniform draws among 3: some hit and some miss, and the distractors get picked too
    assert 0 < hits < picks and picked >= {"21", "22"}
    assert main(["baseline", "--agent", "oracle-random-object", "--data-root", root, "--dataset", "r2r",
                 "--split", "val_unseen", "--out", str(tmp_path / "r2r.json")]) == 2


def _scores(srs, spls=None):
    spls = srs if spls is None else spls
    return [{"instr_id": f"e{i}", "sr": float(s), "spl": float(p)} for i, (s, p) in enumerate(zip(srs, spls))]


def test_paired_comparison_by_hand():
    from qad.eval.compare import paired_comparison

    a = _scores([1, 1, 1, 1, 0, 1, 0, 0], [0.5, 1, 1, 1, 0, 1, 0, 0])
    b = _scores([0, 0, 0, 1, 0, 1, 1, 0])
    res = paired_comparison(a, b, resamples=500)
    assert res["sr"]["diff"] == pytest.approx(100 * (5 - 3) / 8)
    assert res["spl"]["diff"] == pytest.approx(100 * (4.5 - 3) / 8)
    assert (res["sr"]["a_only"], res["sr"]["b_only"]) == (3, 1)
    assert res["sr"]["p"] == pytest.approx(0.625)                     # exact two-sided sign test, 3 of 4
    assert res["sr"]["lo"] <= res["sr"]["diff"] <= res["sr"]["hi"]
    same = paired_comparison(a, a, resamples=100)
    assert same["sr"]["diff"] == same["sr"]["lo"] == same["sr"]["hi"] == 0.0 and same["sr"]["p"] == 1.0
    # the instructions of one path succeed or fail together here: resampling whole paths (200 units, not
    # 400) gives the wider, honest interval
    many_a, many_b = _scores([1, 1, 0, 0] * 100), _scores([0] * 400)
    per_episode = paired_comparison(many_a, many_b, resamples=2000)
    per_path = paired_comparison(many_a, many_b, [f"p{i // 2}" for i in range(400)], resamples=2000)
    assert per_path["num_groups"] == 200 and per_path["sr"]["diff"] == per_episode["sr"]["diff"] == 50.0
    width = {k: r["sr"]["hi"] - r["sr"]["lo"] for k, r in (("episode", per_episode), ("path", per_path))}
    assert width["path"] > 1.2 * width["episode"]


def test_paired_comparison_refuses_different_episodes():
    from qad.eval.compare import paired_comparison

    with pytest.raises(ConfigError, match="not of the same episodes"):
        paired_comparison(_scores([1, 0]), [{"instr_id": "x", "sr": 1.0, "spl": 1.0}, _scores([0, 0])[1]])
    with pytest.raises(ConfigError, match="2 against 1"):
        paired_comparison(_scores([1, 0]), _scores([1]))


def test_cli_evaluate_against_a_second_agent(tiny_root, tmp_path, capsys):
    root = str(tiny_root)
    for agent in ("shortest", "stop"):
        assert main(["baseline", "--agent", agent, "--data-root", root, "--split", "val_unseen",
                     "--out", str(tmp_path / f"{agent}.json")]) == 0
    out = tmp_path / "cmp.json"
    assert main(["evaluate", "--data-root", root, "--split", "val_unseen", "--preds", str(tmp_path / "shortest.json"),
                 "--against", str(tmp_path / "stop.json"), "--resamples", "200", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "95% interval" in printed and "sign test" in printed
    result = json.loads(out.read_text())
    cmp = result["against"]["comparison"]
    stop_sr = result["against"]["summary"]["sr"]
    assert cmp["sr"]["diff"] == pytest.approx(100.0 - stop_sr)
    assert cmp["num_episodes"] == 9 and cmp["num_groups"] == 3           # three paths of three instructions
    assert cmp["sr"]["b_only"] == 0 and cmp["sr"]["a_only"] == round(9 * (100 - stop_sr) / 100)
