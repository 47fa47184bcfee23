"""qad's drop-in ``MatterSim`` module: held to states recorded from the real Matterport3D Simulator (built headless by
tools/build_mattersim.sh; the fixture by tools/mattersim_check.py --fixture), its rules on the tiny root, and a clear
error with no state change for every bad call."""

from __future__ import annotations

import gzip
import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import MatterSim

ROOT = Path(__file__).resolve().parents[1]
FIXTURE = ROOT / "tests" / "fixtures" / "mattersim" / "real_states.jsonl.gz"
FIXTURE_SCANS = {"gZ6f7yhEvPG", "GdvgFV5R1Z5", "8194nk5LbLH", "17DRP5sb8fy"}


def check_tool():
    spec = importlib.util.spec_from_file_location("mattersim_check", ROOT / "tools" / "mattersim_check.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def sim_on(root: Path, *, batch: int = 1, discrete: bool = True) -> MatterSim.Simulator:
    sim = MatterSim.Simulator()
    sim.setNavGraphPath(str(root / "connectivity"))
    sim.setRenderingEnabled(False)
    sim.setDiscretizedViewingAngles(discrete)
    sim.setCameraResolution(640, 480)
    sim.setCameraVFOV(math.radians(60))
    sim.setBatchSize(batch)
    sim.initialize()
    return sim


def snapshot(sim) -> list:
    tool = check_tool()
    return [tool.state_rec(s) if s.location else None for s in sim.getState()]


# ------------------------------------------------------------------ the real simulator's recorded states


@pytest.mark.shared
def test_replays_the_real_simulators_states(shared_data):
    tool = check_tool()
    with gzip.open(FIXTURE, "rt") as f:
        tally = tool.compare_stream(f, MatterSim, str(shared_data / "connectivity"))
    summary = tally.summary()
    assert summary["exact_mismatches"] == 0, summary["first_mismatches"]
    assert tally.scans == FIXTURE_SCANS
    assert set(summary["records_by_mode"]) == set(tool.MODES)
    assert summary["records"] == 5005 and summary["navigable_locations"] == 23257
    assert summary["duet_candidates"] == 304
    # recorded bit for bit here; float32 maths may round differently by one unit on another CPU's numpy
    for field, diff in summary["max_abs_diff"].items():
        assert diff <= 2e-6, (field, diff)


@pytest.mark.shared
def test_the_replay_sees_a_different_rule(shared_data, monkeypatch):
    """A wider field of view (more locations count as visible) must show up as differences in ids and order."""
    tool = check_tool()
    real_set = MatterSim.Simulator.setCameraVFOV
    monkeypatch.setattr(MatterSim.Simulator, "setCameraVFOV", lambda self, v: real_set(self, v * 1.3))
    with gzip.open(FIXTURE, "rt") as f:
        lines = [line for line in f if '"scan":"8194nk5LbLH"' in line]
    tally = tool.compare_stream(lines, MatterSim, str(shared_data / "connectivity"))
    assert tally.n_mismatches > 0
    assert any("navigableLocations" in m or "candidates" in m for m in tally.mismatches)


# ------------------------------------------------------------------ the rules, by hand on the tiny root


def test_navigable_locations_in_view_nearest_the_centre_first(tiny_root):
    # scanA: a0 (0,0) - a1 (2,0); a0 - a5 (-2,0) is an edge to an excluded node; heading 0 looks along +y
    sim = sim_on(tiny_root, discrete=False)
    sim.newEpisode(["scanA"], ["a0"], [math.pi / 2], [0.0])
    state = sim.getState()[0]
    assert [v.viewpointId for v in state.navigableLocations] == ["a0", "a1"]
    a1 = state.navigableLocations[1]
    assert (a1.ix, a1.x, a1.y, a1.z) == (1, 2.0, 0.0, 1.5)
    assert abs(a1.rel_heading) < 1e-6 and a1.rel_elevation == 0.0 and a1.rel_distance == pytest.approx(2.0)
    sim.newEpisode(["scanA"], ["a0"], [0.0], [0.0])  # a1 is 90 degrees to the right: out of the 80-degree view
    assert [v.viewpointId for v in sim.getState()[0].navigableLocations] == ["a0"]
    # at a1, looking east: a2 (5,0) straight ahead, a4 (2,4) at -90 degrees, a0 behind; only a2 in view
    sim.newEpisode(["scanA"], ["a1"], [math.pi / 2 + 0.2], [0.1])
    locs = sim.getState()[0].navigableLocations
    assert [v.viewpointId for v in locs] == ["a1", "a2"]
    assert locs[1].rel_heading == pytest.approx(-0.2, abs=1e-6) and locs[1].rel_elevation == pytest.approx(-0.1)


def test_unrestricted_navigation_sorts_every_neighbour_by_angle(tiny_root):
    sim = MatterSim.Simulator()
    sim.setNavGraphPath(str(tiny_root / "connectivity"))
    sim.setRenderingEnabled(False)
    sim.setRestrictedNavigation(False)
    sim.initialize()
    sim.newEpisode(["scanA"], ["a1"], [2.0], [0.0])  # a2 (east) at pi/2 - 2, a4 (north) at -2, a0 (west) at 3pi/2 - 2
    locs = sim.getState()[0].navigableLocations
    assert [v.viewpointId for v in locs] == ["a1", "a2", "a4", "a0"]
    assert [v.rel_heading for v in locs[1:]] == pytest.approx([math.pi / 2 - 2.0, -2.0, 3 * math.pi / 2 - 2.0])


def test_discretised_views_snap_and_step(tiny_root):
    sim = sim_on(tiny_root)
    sim.newEpisode(["scanA"], ["a0"], [1.45 + 2 * math.pi], [-0.3])  # 1.45 rad -> 90 degrees; -0.3 -> -30 degrees
    state = sim.getState()[0]
    assert (state.heading, state.elevation, state.viewIndex) == (3 * (math.pi / 6), -math.pi / 6, 3)
    sim.makeAction([0], [-5.0], [0.01])  # one step each way, by sign
    assert (state.heading, state.elevation, state.viewIndex, state.step) == (2 * (math.pi / 6), 0.0, 14, 1)
    sim.makeAction([0], [0.0], [1.0])
    sim.makeAction([0], [0.0], [1.0])  # 60 degrees is snapped back to +30
    assert (state.elevation, state.viewIndex) == (math.pi / 6, 26)
    sim.newEpisode(["scanA"], ["a0"], [-0.1], [0.0])  # wraps, then rounds to step 0, not 12
    assert (state.heading, state.viewIndex) == (0.0, 12)
    sim.newEpisode(["scanA"], ["a0"], [math.pi / 12], [0.0])  # a tie rounds away from zero, as C's lround
    assert state.viewIndex == 13


def test_continuous_angles_clamp_the_elevation(tiny_root):
    sim = sim_on(tiny_root, discrete=False)
    sim.newEpisode(["scanA"], ["a0"], [-1.0], [1.5])
    state = sim.getState()[0]
    assert state.heading == pytest.approx(2 * math.pi - 1.0) and state.elevation == 0.94
    assert sim.setElevationLimits(-0.5, 0.5) and not sim.setElevationLimits(-2.0, 0.5)
    sim.makeAction([0], [0.25], [0.0])
    assert state.elevation == 0.5 and state.heading == pytest.approx(2 * math.pi - 0.75)


def test_states_are_updated_in_place_and_a_move_takes_the_candidate(tiny_root):
    sim = sim_on(tiny_root, batch=2)
    sim.newEpisode(["scanA", "scanB"], ["a0", "b0"], [math.pi / 2, 0.0], [0.0, 0.0])
    states = sim.getState()
    target = states[0].navigableLocations[1]
    assert target.viewpointId == "a1" and target.rel_distance > 0
    sim.makeAction([1, 0], [0.0, 0.0], [0.0, 0.0])
    assert sim.getState()[0] is states[0] and states[0].location is target
    assert (target.rel_heading, target.rel_elevation, target.rel_distance) == (0.0, 0.0, 0.0)
    assert (states[0].step, states[1].step, states[1].location.viewpointId) == (1, 1, "b0")
    assert states[0].navigableLocations[0] is target


def test_images_with_rendering_off_are_zeros_of_the_camera_size(tiny_root):
    sim = sim_on(tiny_root)
    sim.newEpisode(["scanB"], ["b1"], [0.0], [0.0])
    state = sim.getState()[0]
    rgb, depth = np.array(state.rgb, copy=False), np.array(state.depth, copy=False)
    assert (rgb.shape, rgb.dtype, depth.shape, depth.dtype) == ((480, 640, 3), np.uint8, (480, 640, 1), np.uint16)
    assert not rgb.any() and not depth.any()


def test_setters_after_initialize_are_ignored_as_in_the_real_one(tiny_root):
    sim = sim_on(tiny_root)
    sim.setNavGraphPath("/nowhere")
    sim.setBatchSize(5)
    sim.newEpisode(["scanB"], ["b0"], [0.0], [0.0])
    assert len(sim.getState()) == 1


# ------------------------------------------------------------------ rendering: refused, or the hook's images


def test_rendering_without_a_renderer_is_refused(tiny_root):
    sim = MatterSim.Simulator()  # rendering is on by default, as in the real one
    sim.setNavGraphPath(str(tiny_root / "connectivity"))
    with pytest.raises(MatterSim.RenderingError, match="setRenderingEnabled\\(False\\)"):
        sim.newEpisode(["scanB"], ["b0"], [0.0], [0.0])
    assert sim.getState() == [] and not sim.initialized


def test_a_plugged_in_renderer_fills_the_images(tiny_root, monkeypatch):
    seen = []

    def render(scan, vp, heading, elevation, width, height, vfov, depth, dataset):
        seen.append((scan, vp, round(heading, 4), width, height, depth))
        return np.full((height, width, 3), 7, np.uint8), np.full((height, width), 9, np.uint16)

    monkeypatch.setattr(MatterSim, "_RENDERER", None)
    MatterSim.set_renderer(render)
    sim = MatterSim.Simulator()
    sim.setNavGraphPath(str(tiny_root / "connectivity"))
    sim.setCameraResolution(8, 6)
    sim.setDepthEnabled(True)
    sim.newEpisode(["scanB"], ["b0"], [0.5], [0.0])
    state = sim.getState()[0]
    assert seen == [("scanB", "b0", 0.5, 8, 6, True)]
    assert state.rgb.shape == (6, 8, 3) and (state.rgb == 7).all() and (state.depth == 9).all()


# ------------------------------------------------------------------ bad calls: a clear error, no state change


@pytest.fixture
def started(tiny_root):
    sim = sim_on(tiny_root, batch=2)
    sim.newEpisode(["scanA", "scanB"], ["a1", "b0"], [1.0, 2.0], [0.0, 0.0])
    sim.makeAction([0, 0], [1.0, 0.0], [0.0, 0.0])
    return sim


@pytest.mark.parametrize(
    "call, error, words",
    [
        (("new", ["scanA", "scanZ"], ["a0", "z0"]), MatterSim.InvalidScanError, ["scanZ", "scans.txt"]),
        (("new", ["scanA", "scanB"], ["a0", "a1"]), MatterSim.InvalidViewpointError, ["a1", "scanB", "element 1"]),
        (("new", ["scanA", "scanB"], ["a5", "b0"]), MatterSim.InvalidViewpointError, ["a5", "excluded", "scanA"]),
        (("new", ["scanA"], ["a0"]), MatterSim.BatchSizeError, ["scanId", "1 entries", "batch size of 2"]),
        (("new", ["scanA"] * 3, ["a0"] * 3), MatterSim.BatchSizeError, ["3 entries"]),
        (("act", [0, 9]), MatterSim.InvalidActionError, ["Invalid action index: 9", "environment 1", "b0"]),
        (("act", [-1, 0]), MatterSim.InvalidActionError, ["-1", "environment 0", "scanA"]),
        (("act", [0]), MatterSim.BatchSizeError, ["index", "batch size of 2"]),
        (("act", [0, 0.5]), TypeError, ["integer", "0.5"]),
        (("new", ["scanA", "scanB"], ["a0", "b0"], [0.3, float("nan")]), ValueError, ["heading", "finite"]),
    ],
)
def test_a_bad_call_raises_and_changes_nothing(started, call, error, words):
    before = snapshot(started)
    with pytest.raises(error) as caught:
        if call[0] == "new":
            n = len(call[1])
            started.newEpisode(call[1], call[2], call[3] if len(call) > 3 else [0.3] * n, [0.2] * n)
        else:
            started.makeAction(call[1], [1.0] * len(call[1]), [1.0] * len(call[1]))
    for word in words:
        assert word in str(caught.value)
    assert snapshot(started) == before


def test_the_errors_keep_the_real_simulators_exception_types():
    assert issubclass(MatterSim.InvalidScanError, IndexError)  # map::at
    assert issubclass(MatterSim.InvalidViewpointError, ValueError)  # std::invalid_argument
    assert issubclass(MatterSim.InvalidActionError, ValueError)  # std::domain_error
    assert issubclass(MatterSim.BatchSizeError, IndexError)  # std::vector::at


def test_make_action_before_an_episode_and_a_missing_graph(tiny_root, tmp_path):
    sim = sim_on(tiny_root)
    with pytest.raises(RuntimeError, match="newEpisode must be called before makeAction"):
        sim.makeAction([0], [0.0], [0.0])
    lost = MatterSim.Simulator()
    lost.setRenderingEnabled(False)
    lost.setNavGraphPath(str(tmp_path / "nothing"))
    with pytest.raises(ValueError, match="Could not open list of scans at: .*nothing/scans.txt"):
        lost.newEpisode(["scanA"], ["a0"], [0.0], [0.0])


def test_a_malformed_graph_names_the_file_and_record(tmp_path):
    from qad.errors import DataError

    conn = tmp_path / "connectivity"
    conn.mkdir()
    (conn / "scans.txt").write_text("bad\n")
    (conn / "bad_connectivity.json").write_text('[{"image_id": "v0", "pose": [1, 2], "included": true, '
                                                 '"unobstructed": [false]}]')  # fmt: skip
    sim = sim_on(tmp_path)
    with pytest.raises(DataError, match=r"bad_connectivity.json \[v0\]: malformed viewpoint record"):
        sim.newEpisode(["bad"], ["v0"], [0.0], [0.0])


def test_importable_from_any_folder(tmp_path):
    out = subprocess.run([sys.executable, "-c", "import MatterSim; print(MatterSim.__file__)"], cwd=tmp_path,
                         capture_output=True, text=True, check=True)  # fmt: skip
    assert Path(out.stdout.strip()).parts[-2:] == ("MatterSim", "__init__.py")  # qad's, not a built .so


@pytest.mark.shared
def test_the_readme_example_runs(shared_data, monkeypatch):
    import re

    text = (ROOT / "README.md").read_text()
    section = text.split("## Use qad's MatterSim with your code", 1)[1].split("\n## ", 1)[0]
    (block,) = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    monkeypatch.chdir(ROOT)
    scope: dict = {}
    exec(block, scope)
    state = scope["state"]
    assert (state.scanId, state.step, state.viewIndex) == ("17DRP5sb8fy", 1, 13)
    assert state.location.viewpointId == "10c252c90fa24ef3b698c6f54d984c5c"


@pytest.mark.shared
def test_the_c_librarys_atan2f_gives_the_same_states(shared_data, monkeypatch):
    """Where numpy's float32 arctan2 is not libm's (SIMD builds), the module calls libm's: that path replays too."""
    from MatterSim import _graph

    with_libm = _graph.libm_atan2f()
    if with_libm is None:
        pytest.skip("no C math library to call through ctypes")
    monkeypatch.setattr(_graph, "_ATAN2F", [with_libm])
    tool = check_tool()
    with gzip.open(FIXTURE, "rt") as f:
        lines = [line for line in f if '"scan":"GdvgFV5R1Z5"' in line]
    tally = tool.compare_stream(lines, MatterSim, str(shared_data / "connectivity"))
    assert tally.records > 100 and tally.n_mismatches == 0
    assert max(tally.max_diff.values()) <= 2e-6  # 0 here (Debian 12, glibc 2.36)


# ------------------------------------------------------------ the simulator v0.1's calls (R2R-EnvDrop and its heirs)


def test_v01_scalar_calls_give_one_snapshot_state(tiny_root):
    sim = MatterSim.Simulator()
    sim.setNavGraphPath(str(tiny_root / "connectivity"))
    sim.setRenderingEnabled(False)
    sim.setDiscretizedViewingAngles(True)
    sim.init()
    sim.newEpisode("scanA", "a0", math.pi / 2, 0)
    first = sim.getState()
    assert isinstance(first, MatterSim.SimState) and first.rgb is None
    assert first.location.point == [0.0, 0.0, 1.5] and first.viewIndex == 15
    assert [v.viewpointId for v in first.navigableLocations] == ["a0", "a1"]
    sim.makeAction(1, 0.0, 0.0)
    moved = sim.getState()
    assert (moved.location.viewpointId, moved.step) == ("a1", 1)
    assert (first.location.viewpointId, first.step) == ("a0", 0)  # v0.1's getState() was a copy
    assert first.navigableLocations[1].rel_distance > 0  # the copy's candidate kept its offsets
    batched = sim_on(tiny_root)  # the same rules as the batched calls
    batched.newEpisode(["scanA"], ["a0"], [math.pi / 2], [0.0])
    batched.makeAction([1], [0.0], [0.0])
    tool = check_tool()
    assert tool.state_rec(moved) == tool.state_rec(batched.getState()[0])
    sim.newEpisode("scanA")  # no viewpoint: a random included one
    assert sim.getState().location.viewpointId in {"a0", "a1", "a2", "a3", "a4"}
    with pytest.raises(MatterSim.InvalidActionError):
        sim.makeAction(7, 0.0, 0.0)
    wide = sim_on(tiny_root, batch=2)
    with pytest.raises(MatterSim.BatchSizeError, match="batch size 1"):
        wide.newEpisode("scanA", "a0", 0.0, 0.0)
    with pytest.raises(TypeError, match="three numbers"):
        sim.makeAction(0, [0.0], 0.0)


def test_a_batched_episode_after_v01_calls_returns_the_list_again(tiny_root):
    sim = sim_on(tiny_root)
    sim.newEpisode("scanB", "b0", 0.0, 0.0)
    assert isinstance(sim.getState(), MatterSim.SimState)
    sim.newEpisode(["scanB"], ["b1"], [0.0], [0.0])
    (state,) = sim.getState()
    assert state.location.viewpointId == "b1"
    with pytest.raises(TypeError, match="heading must be numbers"):
        sim.newEpisode("scanB", "b0", "north", 0.0)
    assert sim.getState()[0] is state and state.location.viewpointId == "b1"
