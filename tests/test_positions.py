"""``agent.map.relative_positions``: DUET's 7-d position of map nodes relative to the agent, held to the formula
written out here, node by node; its per-node geometry is cached on the graph, so a second call at another heading
must still turn the angles and leave the distances."""

import math

import numpy as np
import pytest

from qad.agent.map import relative_positions
from qad.data.graph import ScanGraph, _adjacency, _all_pairs


def _graph() -> ScanGraph:
    # a chain 0-1-2-3 with a rise at 3 and a node 4 at the position of 0 (stairs above it: unreachable)
    positions = np.array([[0, 0, 0], [0, 2, 0], [3, 2, 0], [3, 2, 1.5], [0, 0, 0]], dtype=np.float64)
    adjacency = _adjacency(5, [(0, 1), (1, 2), (2, 3)])
    dist, pred = _all_pairs(5, positions, adjacency)
    return ScanGraph("s", [f"v{i}" for i in range(5)], positions, adjacency, dist, pred, np.ones((5, 5), bool))


def _expected(g: ScanGraph, cur: int, node: int, heading: float, elevation: float) -> list[float]:
    dx, dy, dz = g.positions[node] - g.positions[cur]
    flat, euclid = math.hypot(dx, dy), math.sqrt(dx * dx + dy * dy + dz * dz)
    if euclid < 1e-6:  # the agent's own position: straight ahead
        h, e = heading, elevation
    else:
        h, e = math.atan2(dx, dy) % (2 * math.pi), math.atan2(dz, flat)
    rh, re = h - heading, e - elevation
    return [math.sin(rh), math.cos(rh), math.sin(re), math.cos(re), euclid / 30, g.dist[cur, node] / 30,
            g.hops[cur, node] / 10]


@pytest.mark.parametrize("heading, elevation", [(0.0, 0.0), (1.2, 0.0), (4.0, -0.3)])
def test_relative_positions_follow_the_formula_at_every_heading(heading, elevation):
    g = _graph()
    relative_positions(g, 1, [0, 2, 3], 2.5)                        # fill the cache at another heading first
    nodes = [1, 3, 0, 1, 4, 2]                                      # the current node itself, a repeat, one unreachable
    got = relative_positions(g, 1, nodes, heading, elevation)
    assert got.dtype == np.float32 and got.shape == (6, 7)
    want = np.array([_expected(g, 1, n, heading, elevation) for n in nodes], dtype=np.float32)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    assert got[0, :4].tolist() == [0.0, 1.0, 0.0, 1.0]              # its own node: heading 0, elevation 0 relative
    assert np.isinf(got[4, 5]) and got[4, 6] == pytest.approx(-0.1)  # unreachable: distance inf, hops -1
    assert got[2, 4] == pytest.approx(2 / 30) and got[2, 6] == pytest.approx(0.1)


def test_relative_positions_of_no_nodes_and_from_each_node():
    g = _graph()
    assert relative_positions(g, 0, [], 1.0).shape == (0, 7)
    for cur in range(5):
        got = relative_positions(g, cur, range(5), 0.7)
        want = np.array([_expected(g, cur, n, 0.7, 0.0) for n in range(5)], dtype=np.float32)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
