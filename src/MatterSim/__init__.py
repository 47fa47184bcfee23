"""qad's drop-in for the Matterport3D Simulator's Python module (``import MatterSim``), rendering off.

The real simulator (peteanderson80/Matterport3DSimulator) is a C++/OpenGL build; VLN code that runs over precomputed
image features uses only its navigation graph, its 36 discretised views and its agent state. This module gives that
API from the connectivity files alone, with the simulator's rules (src/lib/MatterSim.cpp, NavGraph.cpp):

- ``navigableLocations``: the current location first, then every ``unobstructed`` and ``included`` neighbour whose
  horizontal direction lies within half the camera's horizontal field of view (``vfov * width / height / 2``) of the
  heading (all of them with ``setRestrictedNavigation(False)``), sorted by ``sqrt(rel_heading**2 +
  rel_elevation**2)``; positions and offsets in 32-bit floats, as the simulator's ``glm::vec3``;
- headings wrapped to [0, 2 pi); with discretised views, snapped to the 30-degree grid and the elevation to -30, 0
  or +30 degrees (``viewIndex`` = heading step + 12 * elevation row), and ``makeAction``'s heading / elevation
  taken as one step by sign; otherwise the elevation is clamped to the limits (``setElevationLimits``);
- ``getState()`` returns the same SimState objects, updated in place, as the real one does.

Unlike the real one, a bad call (unknown scan or viewpoint, action index out of range, lists of the wrong length)
raises before anything changes. ``rgb`` and ``depth`` are zero images of the camera's size, as the real simulator
gives them with rendering off. Rendering needs the Matterport3D skybox images and a renderer: without one plugged in
with :func:`set_renderer`, enabling it is refused at ``initialize``. Checked against the real simulator by
``tools/mattersim_check.py`` (docs/mattersim.md).
"""

from __future__ import annotations

import math
import operator
import random as _random
from collections.abc import Callable, Sequence
from typing import Any, cast

import numpy as np

from ._graph import InvalidScanError, NavGraph, atan2f, nav_graph

__all__ = [
    "BatchSizeError",
    "InvalidActionError",
    "InvalidScanError",
    "InvalidViewpointError",
    "RenderingError",
    "SimState",
    "Simulator",
    "ViewPoint",
    "set_renderer",
]

HEADING_COUNT = 12  # discretised headings
ELEVATION_INCREMENT = math.pi / 6.0  # 30 degrees up / down
TWO_PI = math.pi * 2.0


class InvalidViewpointError(ValueError):
    """A viewpoint id that the scan lacks or excludes (the real simulator raises ValueError)."""


class InvalidActionError(ValueError):
    """An action index outside ``navigableLocations`` (the real simulator raises ValueError)."""


class BatchSizeError(IndexError, ValueError):
    """Argument lists whose length is not the batch size (the real one raises IndexError when they are short)."""


class RenderingError(RuntimeError):
    """Rendering requested with no renderer plugged in."""


# (scan_id, viewpoint_id, heading, elevation, width, height, vfov, depth, dataset_path) -> (rgb, depth or None)
Renderer = Callable[[str, str, float, float, int, int, float, bool, str], tuple[np.ndarray, "np.ndarray | None"]]
_RENDERER: Renderer | None = None


def set_renderer(renderer: Renderer | None) -> None:
    """Plug in the function that renders a view (or None to remove it): called for every state after ``newEpisode``
    and ``makeAction`` when rendering is enabled, it returns the BGR image ``[height, width, 3]`` uint8 and, when
    depth is enabled, the depth ``[height, width]`` or ``[height, width, 1]`` uint16 (else None)."""
    global _RENDERER
    _RENDERER = renderer


class ViewPoint:
    """A viewpoint as the simulator reports it: ``x, y, z`` in world metres, ``rel_*`` relative to the camera."""

    __slots__ = ("viewpointId", "ix", "x", "y", "z", "rel_heading", "rel_elevation", "rel_distance")

    def __init__(self, viewpointId: str, ix: int, x: float, y: float, z: float, rel_heading: float = 0.0,
                 rel_elevation: float = 0.0, rel_distance: float = 0.0):  # fmt: skip
        self.viewpointId = viewpointId
        self.ix = ix
        self.x = x
        self.y = y
        self.z = z
        self.rel_heading = rel_heading
        self.rel_elevation = rel_elevation
        self.rel_distance = rel_distance

    @property
    def point(self) -> list[float]:
        """``[x, y, z]``, the simulator v0.1's name for the position."""
        return [self.x, self.y, self.z]

    def __repr__(self) -> str:
        return (
            f"ViewPoint({self.viewpointId!r}, ix={self.ix}, rel_heading={self.rel_heading:.4f}, "
            f"rel_elevation={self.rel_elevation:.4f}, rel_distance={self.rel_distance:.3f})"
        )


class SimState:
    """One batch element's state; the same object is updated by every call, as in the real simulator."""

    def __init__(self, width: int, height: int):
        self.scanId = ""
        self.step = 0
        self.rgb = np.zeros((height, width, 3), dtype=np.uint8)
        self.depth = np.zeros((height, width, 1), dtype=np.uint16)
        self.location: ViewPoint | None = None
        self.heading = 0.0
        self.elevation = 0.0
        self.viewIndex = 0
        self._navigable: list[ViewPoint] = []

    @property
    def navigableLocations(self) -> list[ViewPoint]:
        """The current location, then the navigable neighbours in view, nearest the image centre first (a new list
        on every read, of the same ViewPoint objects)."""
        return list(self._navigable)

    def __repr__(self) -> str:
        where = self.location.viewpointId if self.location else None
        return f"SimState(scanId={self.scanId!r}, viewpoint={where!r}, heading={self.heading:.4f}, " + (
            f"elevation={self.elevation:.4f}, viewIndex={self.viewIndex}, step={self.step})"
        )


def _snapshot(state: SimState, rendered: bool) -> SimState:
    """A copy of a state and its ViewPoints, as v0.1's getState() returns (not updated by later calls); ``rgb`` a
    copy of the image when rendering, else None."""
    copy = object.__new__(SimState)
    copy.__dict__.update(state.__dict__)
    copy.rgb = state.rgb.copy() if rendered else None  # type: ignore[assignment]
    copy.depth = None  # type: ignore[assignment]
    copy.location = _copy_viewpoint(state.location) if state.location else None
    copy._navigable = [_copy_viewpoint(v) for v in state._navigable]
    return copy


def _copy_viewpoint(v: ViewPoint) -> ViewPoint:
    return ViewPoint(v.viewpointId, v.ix, v.x, v.y, v.z, v.rel_heading, v.rel_elevation, v.rel_distance)


def _lround(x: float) -> int:
    """C's lround: nearest integer, halves away from zero."""
    whole = math.floor(abs(x))
    step = whole + 1 if abs(x) - whole >= 0.5 else whole
    return int(step if x >= 0 else -step)


def _floats(name: str, values: Any, size: int) -> list[float]:
    values = _sized(name, values, size)
    try:
        out = [float(v) for v in values]
    except (TypeError, ValueError):
        raise TypeError(f"MatterSim: {name} must be numbers, got {list(values)!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"MatterSim: {name} must be finite numbers, got {out!r}")
    return out


def _sized(name: str, values: Any, size: int) -> list[Any]:
    if isinstance(values, (str, bytes)) or not hasattr(values, "__len__"):
        raise TypeError(f"MatterSim: {name} must be a list with one entry per batch element, got {values!r}")
    values = list(values)
    if len(values) != size:
        raise BatchSizeError(f"MatterSim: {name} has {len(values)} entries for a batch size of {size}")
    return values


class Simulator:
    """The simulator's Python API (``MatterSim.Simulator``), rendering off."""

    def __init__(self) -> None:
        self.width = 320
        self.height = 240
        self.vfov = 0.8
        self.minElevation = -0.94
        self.maxElevation = 0.94
        self.navGraphPath = "./connectivity"
        self.datasetPath = "./data/v1/scans/"
        self.initialized = False
        self.renderingEnabled = True
        self.discretizeViews = False
        self.restrictedNavigation = True
        self.preloadImages = False
        self.renderDepth = False
        self.batchSize = 1
        self.cacheSize = 200
        self.randomSeed = 1
        self._states: list[SimState] = []
        self._graph: NavGraph | None = None
        self._episode_started = False
        self._v01 = False  # started by v0.1's scalar newEpisode: getState() returns one snapshot
        self._rng: _random.Random | None = None

    # setters: like the real ones, those of settings fixed at initialize() are ignored afterwards
    def setDatasetPath(self, path: str) -> None:
        if not self.initialized:
            self.datasetPath = str(path)

    def setNavGraphPath(self, path: str) -> None:
        if not self.initialized:
            self.navGraphPath = str(path)

    def setRenderingEnabled(self, value: bool) -> None:
        if not self.initialized:
            self.renderingEnabled = bool(value)

    def setCameraResolution(self, width: int, height: int) -> None:
        self.width = operator.index(width)
        self.height = operator.index(height)

    def setCameraVFOV(self, vfov: float) -> None:
        self.vfov = float(vfov)

    def setElevationLimits(self, min: float, max: float) -> bool:
        if min < 0.0 and min > -math.pi / 2.0 and max > 0.0 and max < math.pi / 2.0:
            self.minElevation, self.maxElevation = float(min), float(max)
            return True
        return False

    def setDiscretizedViewingAngles(self, value: bool) -> None:
        if not self.initialized:
            self.discretizeViews = bool(value)

    def setRestrictedNavigation(self, value: bool) -> None:
        if not self.initialized:
            self.restrictedNavigation = bool(value)

    def setPreloadingEnabled(self, value: bool) -> None:
        if not self.initialized:
            self.preloadImages = bool(value)

    def setDepthEnabled(self, value: bool) -> None:
        if not self.initialized:
            self.renderDepth = bool(value)

    def setBatchSize(self, size: int) -> None:
        if not self.initialized:
            size = operator.index(size)
            if size < 1:
                raise BatchSizeError(f"MatterSim: batch size must be at least 1, got {size}")
            self.batchSize = size

    def setCacheSize(self, size: int) -> None:
        if not self.initialized:
            self.cacheSize = operator.index(size)

    def setSeed(self, seed: int) -> None:
        if not self.initialized:
            self.randomSeed = operator.index(seed)

    def initialize(self) -> None:
        if self.renderingEnabled and _RENDERER is None:
            raise RenderingError(
                "MatterSim (qad's drop-in): rendering needs the Matterport3D skybox images and a renderer, and this "
                "module has none plugged in: call sim.setRenderingEnabled(False) before initialize() and use "
                "precomputed image features, or plug one in with MatterSim.set_renderer()"
            )
        self._states = [SimState(self.width, self.height) for _ in range(self.batchSize)]
        self.initialized = True

    def init(self) -> None:
        """The simulator v0.1's name of initialize() (R2R-EnvDrop and the code built on it)."""
        self.initialize()

    def _random(self) -> _random.Random:
        if self._rng is None:
            self._rng = _random.Random(self.randomSeed)
        return self._rng

    def _nav(self) -> NavGraph:
        if self._graph is None:
            self._graph = nav_graph(self.navGraphPath)
        return self._graph

    def newEpisode(
        self,
        scanId: Sequence[str] | str,
        viewpointId: Sequence[str] | str = "",
        heading: Sequence[float] | float = 0.0,
        elevation: Sequence[float] | float = 0.0,
    ) -> None:
        """Batched: one list entry per batch element. With a string scan id, the simulator v0.1's call
        ``newEpisode(scanId, viewpointId="", heading=0, elevation=0)`` (batch size 1; an empty viewpoint id starts at a
        random included viewpoint), after which ``getState()`` returns one state, as v0.1's does."""
        if isinstance(scanId, str):
            self._new_episode_v01(scanId, viewpointId, heading, elevation)
            return
        if not self.initialized:
            self.initialize()
        n = self.batchSize
        scans = [str(s) for s in _sized("scanId", scanId, n)]
        vps = [str(v) for v in _sized("viewpointId", viewpointId, n)]
        headings, elevations = _floats("heading", heading, n), _floats("elevation", elevation, n)
        graph = self._nav()
        starts = []
        for i, (scan_id, vp) in enumerate(zip(scans, vps)):  # every check before any change
            scan = graph.scan(scan_id)
            ix = scan.index.get(vp)
            if ix is None:
                raise InvalidViewpointError(
                    f"MatterSim: Could not find viewpointId: {vp}, is viewpoint id valid? (scan {scan_id}, "
                    f"batch element {i})"
                )
            if not scan.included[ix]:
                raise InvalidViewpointError(
                    f"MatterSim: ViewpointId: {vp}, is excluded from the connectivity graph (scan {scan_id}, "
                    f"batch element {i})"
                )
            starts.append((scan, ix))
        for state, scan_id, (scan, ix) in zip(self._states, scans, starts):
            state.step = 0
            state.scanId = scan_id
            x, y, z = (float(c) for c in scan.positions[ix])
            state.location = ViewPoint(scan.viewpoints[ix], int(ix), x, y, z)
        self._set_heading_elevation(headings, elevations)
        self._episode_started = True
        self._v01 = False
        self._populate_navigable()
        self._render()

    def _new_episode_v01(self, scan_id: str, vp: Any, heading: Any, elevation: Any) -> None:
        if not isinstance(vp, str) or np.ndim(heading) or np.ndim(elevation):
            raise TypeError(
                "MatterSim: newEpisode takes lists (one entry per batch element) or, as in v0.1, a scan id, a "
                f"viewpoint id and two numbers; got {scan_id!r}, {vp!r}, {heading!r}, {elevation!r}"
            )
        if self.batchSize != 1:
            raise BatchSizeError(
                f"MatterSim: v0.1's newEpisode({scan_id!r}, ...) needs batch size 1, not {self.batchSize}"
            )
        if not vp:
            if not self.initialized:
                self.initialize()
            scan = self._nav().scan(scan_id)
            choices = np.flatnonzero(scan.included)
            if len(choices) == 0:
                raise InvalidViewpointError(f"MatterSim: ScanId: {scan_id} has no included viewpoints!")
            vp = scan.viewpoints[int(choices[self._random().randrange(len(choices))])]
        self.newEpisode([scan_id], [vp], [heading], [elevation])
        self._v01 = True

    def newRandomEpisode(self, scanId: Sequence[str]) -> None:
        """A random included viewpoint and heading per scan (elevation 0), from a generator seeded by setSeed (the
        real simulator's draws, from its C++ generators, differ)."""
        if not self.initialized:
            self.initialize()
        scans = [str(s) for s in _sized("scanId", scanId, self.batchSize)]
        graph = self._nav()
        rng = self._random()
        vps, headings = [], []
        for scan_id in scans:
            scan = graph.scan(scan_id)
            choices = np.flatnonzero(scan.included)
            if len(choices) == 0:
                raise InvalidViewpointError(f"MatterSim: ScanId: {scan_id} has no included viewpoints!")
            vps.append(scan.viewpoints[int(choices[rng.randrange(len(choices))])])
            headings.append(rng.uniform(0.0, TWO_PI))
        self.newEpisode(scans, vps, headings, [0.0] * len(scans))

    def getState(self) -> Any:
        """The batch's SimStates (the same objects, updated in place); after v0.1's scalar newEpisode, one copy of the
        state, as v0.1's getState() returns (``rgb`` None with rendering off)."""
        if self._v01:
            return _snapshot(self._states[0], self.renderingEnabled)
        return list(self._states)

    def makeAction(self, index: Sequence[int] | int, heading: Sequence[float] | float,
                   elevation: Sequence[float] | float) -> None:  # fmt: skip
        """Batched lists, or v0.1's ``makeAction(index, heading, elevation)`` with numbers (batch size 1)."""
        if isinstance(index, (int, np.integer)):
            if self.batchSize != 1:
                raise BatchSizeError(f"MatterSim: makeAction({index!r}, ...) needs batch size 1, not {self.batchSize}")
            if np.ndim(heading) or np.ndim(elevation):
                raise TypeError("MatterSim: makeAction takes three lists, or three numbers as in v0.1")
            self.makeAction([index], [cast(float, heading)], [cast(float, elevation)])
            return
        if not self._episode_started:
            raise RuntimeError("MatterSim: newEpisode must be called before makeAction")
        n = self.batchSize
        raw = _sized("index", index, n)
        headings, elevations = _floats("heading", heading, n), _floats("elevation", elevation, n)
        moves = []
        for i, (value, state) in enumerate(zip(raw, self._states)):
            try:
                k = operator.index(value)
            except TypeError:
                raise TypeError(
                    f"MatterSim: action index must be an integer, got {value!r} in environment {i}"
                ) from None
            if k < 0 or k >= len(state._navigable):
                where = state.location.viewpointId if state.location else None
                raise InvalidActionError(
                    f"MatterSim: Invalid action index: {k} in environment {i} of {n} (scan {state.scanId}, "
                    f"viewpoint {where}: {len(state._navigable)} navigable locations)"
                )
            moves.append(k)
        new_h, new_e = [], []
        for state, k, h, e in zip(self._states, moves, headings, elevations):
            loc = state._navigable[k]
            loc.rel_heading = loc.rel_elevation = loc.rel_distance = 0.0
            state.location = loc
            state.step += 1
            if self.discretizeViews:  # one step by sign (0 stays 0)
                h = TWO_PI / HEADING_COUNT if h > 0.0 else -TWO_PI / HEADING_COUNT if h < 0.0 else h
                e = ELEVATION_INCREMENT if e > 0.0 else -ELEVATION_INCREMENT if e < 0.0 else e
            new_h.append(state.heading + h)
            new_e.append(state.elevation + e)
        self._set_heading_elevation(new_h, new_e)
        self._populate_navigable()
        self._render()

    def close(self) -> None:
        self.initialized = False

    def resetTimers(self) -> None:
        pass

    def timingInfo(self) -> str:
        return "MatterSim (qad's drop-in): no rendering, no timers\n"

    def _set_heading_elevation(self, headings: list[float], elevations: list[float]) -> None:
        for state, h, e in zip(self._states, headings, elevations):
            h = math.fmod(h, TWO_PI)
            while h < 0.0:
                h += TWO_PI
            if self.discretizeViews:
                increment = TWO_PI / HEADING_COUNT
                step = _lround(h / increment)
                if step == HEADING_COUNT:
                    step = 0
                state.heading = step * increment
                if e < -ELEVATION_INCREMENT / 2.0:
                    state.elevation, state.viewIndex = -ELEVATION_INCREMENT, step
                elif e > ELEVATION_INCREMENT / 2.0:
                    state.elevation, state.viewIndex = ELEVATION_INCREMENT, step + 2 * HEADING_COUNT
                else:
                    state.elevation, state.viewIndex = 0.0, step + HEADING_COUNT
            else:
                state.heading = h
                state.elevation = max(min(e, self.maxElevation), self.minElevation)

    def _populate_navigable(self) -> None:
        graph = self._nav()
        cos_half_hfov = math.cos(self.vfov * self.width / self.height / 2.0)
        for state in self._states:
            loc = state.location
            assert loc is not None
            scan = graph.scan(state.scanId)
            nb = scan.neighbours(loc.ix)
            adjusted = math.pi / 2.0 - state.heading
            cam = np.array([math.cos(adjusted), math.sin(adjusted)], dtype=np.float32)
            found = [loc]
            if len(nb.index):
                dx, dy = nb.xy[:, 0], nb.xy[:, 1]
                cos_angle = nb.normed[:, 0] * cam[0] + nb.normed[:, 1] * cam[1]
                rel_heading = atan2f(dx * cam[1] - dy * cam[0], dx * cam[0] + dy * cam[1])
                rel_elevation = nb.elevation - state.elevation
                keep = (
                    range(len(nb.index))
                    if not self.restrictedNavigation
                    else np.flatnonzero(cos_angle >= cos_half_hfov)
                )
                for k in keep:
                    i = int(nb.index[k])
                    x, y, z = (float(c) for c in scan.positions[i])
                    found.append(
                        ViewPoint(
                            scan.viewpoints[i],
                            i,
                            x,
                            y,
                            z,
                            float(rel_heading[k]),
                            float(rel_elevation[k]),
                            float(nb.distance[k]),
                        )  # fmt: skip
                    )
            # a stable sort: libstdc++'s std::sort is an insertion sort (stable) up to 16 elements
            found.sort(key=lambda v: math.sqrt(v.rel_heading * v.rel_heading + v.rel_elevation * v.rel_elevation))
            state._navigable = found

    def _render(self) -> None:
        if not self.renderingEnabled:
            return
        renderer = _RENDERER
        if renderer is None:
            raise RenderingError("MatterSim (qad's drop-in): the renderer was removed after initialize()")
        for state in self._states:
            assert state.location is not None
            rgb, depth = renderer(
                state.scanId, state.location.viewpointId, state.heading, state.elevation, self.width, self.height,
                self.vfov, self.renderDepth, self.datasetPath,
            )  # fmt: skip
            state.rgb[...] = np.asarray(rgb, dtype=np.uint8).reshape(state.rgb.shape)
            if self.renderDepth and depth is not None:
                state.depth[...] = np.asarray(depth, dtype=np.uint16).reshape(state.depth.shape)
