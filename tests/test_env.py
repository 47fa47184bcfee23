"""The graph environment, its experts and the map tensors, on a tiny hand-made graph."""

import json
import math

import numpy as np
import pytest

from qad.data.annotations import Episode
from qad.data.geometry import angle_feature, heading_elevation, view_index, wrap_angle
from qad.data.graph import GraphStore
from qad.env import NavEnv
from qad.env.expert import spl_expert_action, teacher_path_action
from qad.errors import ConfigError


def _pose(x, y, z=1.5):
    return [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]


def write_line_scan(root, scan="scanA"):
    """a - b - c - d along +y (2 m apart), plus e east of b, and x not included."""
    coords = {"a": (0, 0), "b": (0, 2), "c": (0, 4), "d": (0, 6), "e": (2, 2), "x": (5, 5)}
    names = list(coords)
    edges = {("a", "b"), ("b", "c"), ("c", "d"), ("b", "e"), ("x", "a")}
    recs = []
    for n in names:
        recs.append({
            "image_id": n, "pose": _pose(*coords[n]), "included": n != "x", "height": 1.5,
            "unobstructed": [((n, m) in edges or (m, n) in edges) for m in names],
            "visible": [m != n for m in names],
        })
    (root / "connectivity").mkdir(parents=True, exist_ok=True)
    (root / "connectivity" / f"{scan}_connectivity.json").write_text(json.dumps(recs))
    return root


@pytest.fixture
def graphs(tmp_path, monkeypatch):
    monkeypatch.setenv("QAD_CACHE", str(tmp_path / "cache"))
    write_line_scan(tmp_path / "root")
    return GraphStore(tmp_path / "root")


def episode(path, heading=0.0, goals=None):
    return Episode(instr_id="1_0", dataset="r2r", scan="scanA", path=path, heading=heading,
                   instruction="walk", goals=goals or [path[-1]])


def test_graph_excludes_uncluded_and_weights_by_distance(graphs):
    g = graphs["scanA"]
    assert "x" not in g and len(g) == 5
    assert g.distance("a", "d") == pytest.approx(6.0)
    assert g.distance("e", "d") == pytest.approx(2 + 4)
    assert g.path("a", "d") == ["a", "b", "c", "d"]
    assert g.hops[g.idx("a"), g.idx("e")] == 2


def test_graph_cache_is_reused(graphs, tmp_path):
    graphs["scanA"]
    files = list((tmp_path / "cache").rglob("*.npz"))
    assert len(files) == 1
    again = GraphStore(tmp_path / "root")["scanA"]
    assert again.distance("a", "c") == pytest.approx(4.0)


def test_candidate_angles_follow_simulator_conventions(graphs):
    g = graphs["scanA"]
    cands = {c.viewpoint: c for c in g.candidates("b")}
    assert set(cands) == {"a", "c", "e"}
    assert cands["c"].heading == pytest.approx(0.0)             # +y is heading 0
    assert cands["e"].heading == pytest.approx(math.pi / 2)     # +x is clockwise 90 degrees
    assert cands["a"].heading == pytest.approx(math.pi)
    assert cands["c"].view_index == 12 and cands["e"].view_index == 15 and cands["a"].view_index == 18
    assert view_index(math.radians(350), math.radians(-31)) == 0
    assert view_index(math.radians(14), math.radians(20)) == 24
    h, e = heading_elevation(np.array([[1.0, 0, 1.0]]))
    assert h[0] == pytest.approx(math.pi / 2) and e[0] == pytest.approx(math.pi / 4)
    np.testing.assert_allclose(angle_feature(math.pi / 2, 0.0), [1, 0, 0, 1], atol=1e-6)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_env_moves_along_shortest_path_and_records_every_hop(graphs):
    env = NavEnv(graphs, None, max_steps=5)
    obs = env.reset([episode(["a", "b", "c", "d"], heading=math.pi / 2)])
    assert obs[0].viewpoint == "a"
    rel = {c.viewpoint: c.rel_heading for c in obs[0].candidates}
    assert rel["b"] == pytest.approx(-math.pi / 2)              # b is ahead (+y), agent faces +x
    obs = env.step(["d"])                                       # a non-neighbour: walked a->b->c->d
    traj = env.trajectories()[0]["trajectory"]
    assert [t[0] for t in traj] == ["a", "b", "c", "d"]
    assert traj[-1][1] == pytest.approx(0.0)                    # heading = direction of travel
    assert obs[0].step == 1 and not obs[0].done
    env.step([None])
    assert env.all_done and env.agents[0].stopped


def test_env_stops_at_max_steps(graphs):
    env = NavEnv(graphs, None, max_steps=2)
    env.reset([episode(["a", "b"])])
    env.step(["b"])
    env.step(["a"])
    assert env.all_done and not env.agents[0].stopped
    env.step(["c"])                                              # ignored once done
    assert env.trajectories()[0]["trajectory"][-1][0] == "a"


def test_spl_expert_and_teacher_forcing(graphs):
    g = graphs["scanA"]
    ep = episode(["a", "b", "c", "d"])
    i = g.idx
    assert spl_expert_action(g, ep, i("b"), [i("a"), i("c"), i("e")]) == i("c")
    assert spl_expert_action(g, ep, i("d"), [i("c")]) is None
    # backtracking: from e the frontier node c is best although it is not a neighbour
    assert spl_expert_action(g, ep, i("e"), [i("a"), i("c")]) == i("c")
    assert teacher_path_action(g, ep, i("a"), 0) == i("b")
    assert teacher_path_action(g, ep, i("d"), 3) is None
    assert teacher_path_action(g, ep, i("e"), 2) == i("b")      # off the path: next hop to the goal


def test_ndtw_expert_follows_a_non_shortest_reference(graphs):
    """Reference a-b-e-b-c: from b (after a) the expert goes to e, not to the goal-ward c."""
    from qad.env.expert import ndtw_expert_action

    g = graphs["scanA"]
    i = g.idx
    ep = episode(["a", "b", "e", "b", "c"])
    assert ndtw_expert_action(g, ep, i("b"), [i("c"), i("e")], [i("a"), i("b")]) == i("e")
    assert ndtw_expert_action(g, ep, i("e"), [i("c")], [i("a"), i("b"), i("e")]) == i("c")
    assert ndtw_expert_action(g, ep, i("c"), [i("d")], [i("a"), i("b"), i("e"), i("b"), i("c")]) is None


def _stairs(tmp_path):
    """a; b 40 degrees east of north of a; c up a flight of stairs north of b (elevation 36.9 degrees)."""
    coords = {"a": (0.0, 0.0, 1.5), "b": (2 * math.sin(math.radians(40)), 2 * math.cos(math.radians(40)), 1.5)}
    coords["c"] = (coords["b"][0], coords["b"][1] + 2.0, 3.0)
    names, edges = list(coords), {("a", "b"), ("b", "c")}
    recs = [{"image_id": n, "pose": _pose(*coords[n]), "included": True, "height": 1.5,
             "unobstructed": [(n, m) in edges or (m, n) in edges for m in names],
             "visible": [m != n for m in names]} for n in names]
    (tmp_path / "root" / "connectivity").mkdir(parents=True)
    (tmp_path / "root" / "connectivity" / "scanA_connectivity.json").write_text(json.dumps(recs))
    return GraphStore(tmp_path / "root", cache=None)


def test_the_simulator_heading_rule_snaps_the_start_and_looks_along_the_candidates_view(tmp_path):
    graphs = _stairs(tmp_path)
    sim = NavEnv(graphs, None, max_steps=5)                     # the simulator's rule by default
    for start, snapped in ((0.2, 0.0), (0.3, 30.0), (math.pi / 12, 30.0), (-0.2, 0.0), (2 * math.pi - 0.3, 330.0)):
        assert math.degrees(sim.reset([episode(["a", "b"], heading=start)])[0].heading) == pytest.approx(snapped)
    obs = sim.step(["b"])[0]                                    # b's view from a: heading 30, elevation 0
    assert (math.degrees(obs.heading), obs.elevation) == (pytest.approx(30.0), 0.0)
    rel = {c.viewpoint: c for c in obs.candidates}
    assert math.degrees(rel["c"].rel_heading) == pytest.approx(-30.0)
    obs = sim.step(["c"])[0]                                    # up the stairs: the +30 row, heading 0
    assert (math.degrees(obs.heading), math.degrees(obs.elevation)) == (pytest.approx(0.0), pytest.approx(30.0))
    assert math.degrees(obs.candidates[0].rel_elevation) == pytest.approx(-36.87 - 30.0, abs=0.01)
    assert [t[2] for t in sim.trajectories()[0]["trajectory"]] == pytest.approx([0, 0, math.radians(30)])
    sim.reset([episode(["a", "c"], heading=0.3)])
    sim.step(["c"])                                             # two hops: the last hop's view
    assert math.degrees(sim.agents[0].elevation) == pytest.approx(30.0)
    exact = NavEnv(graphs, None, max_steps=5, heading_rule="exact")
    assert exact.reset([episode(["a", "b"], heading=0.3)])[0].heading == 0.3
    obs = exact.step(["b"])[0]
    assert (math.degrees(obs.heading), obs.elevation) == (pytest.approx(40.0), 0.0)
    with pytest.raises(ConfigError, match="heading rule 'duet': choose from exact, simulator"):
        NavEnv(graphs, heading_rule="duet")
