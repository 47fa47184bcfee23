"""Matterport3D simulator angle conventions.

Heading 0 looks along +y and grows clockwise towards +x; elevation is positive upwards.
The 36 discretised views are indexed ``12 * e + h``: heading index h = 0..11 in 30 degree steps,
elevation index e = 0, 1, 2 for -30, 0, +30 degrees.
"""

from __future__ import annotations

import math

import numpy as np

NUM_VIEWS = 36
HEADINGS_PER_ELEVATION = 12
VIEW_STEP = math.radians(30.0)
TWO_PI = 2.0 * math.pi
HEADING_RULES = ("exact", "simulator")  # where an environment turns the agent: qad.env.env's docstring


def wrap_angle(angle):
    """Map an angle (scalar or array) to (-pi, pi]."""
    wrapped = np.mod(np.asarray(angle, dtype=np.float64) + math.pi, TWO_PI) - math.pi
    wrapped = np.where(wrapped == -math.pi, math.pi, wrapped)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def heading_elevation(delta_xyz) -> tuple[np.ndarray, np.ndarray]:
    """Absolute heading in [0, 2pi) and elevation of displacement vectors ``[..., 3]``."""
    d = np.asarray(delta_xyz, dtype=np.float64)
    heading = np.mod(np.arctan2(d[..., 0], d[..., 1]), TWO_PI)
    elevation = np.arctan2(d[..., 2], np.hypot(d[..., 0], d[..., 1]))
    return heading, elevation


def view_angles(view_index):
    """Centre heading in [0, 2pi) and elevation of view index (scalar or array)."""
    idx = np.asarray(view_index)
    heading = (idx % HEADINGS_PER_ELEVATION) * VIEW_STEP
    elevation = (idx // HEADINGS_PER_ELEVATION - 1) * VIEW_STEP
    return heading, elevation


def snap_heading(heading: float) -> float:
    """The simulator's discretised heading: the nearest 30-degree step in [0, 2pi), a half step rounding up (C's
    ``lround`` on a non-negative angle), so 345 degrees and above become 0."""
    step = math.floor(math.fmod(heading, TWO_PI) % TWO_PI / VIEW_STEP + 0.5) % HEADINGS_PER_ELEVATION
    return step * VIEW_STEP


def view_index(heading, elevation):
    """The view whose centre is nearest in angle to an absolute heading and elevation."""
    h = np.rint(np.mod(np.asarray(heading, dtype=np.float64), TWO_PI) / VIEW_STEP).astype(np.int64)
    h = h % HEADINGS_PER_ELEVATION
    e = np.clip(np.rint(np.asarray(elevation, dtype=np.float64) / VIEW_STEP).astype(np.int64) + 1, 0, 2)
    out = e * HEADINGS_PER_ELEVATION + h
    return int(out) if np.ndim(out) == 0 else out


def angle_feature(rel_heading, rel_elevation, repeat: int = 1) -> np.ndarray:
    """``[sin h, cos h, sin e, cos e]`` per angle pair, tiled ``repeat`` times: ``[..., 4 * repeat]``."""
    h = np.asarray(rel_heading, dtype=np.float64)
    e = np.asarray(rel_elevation, dtype=np.float64)
    feat = np.stack([np.sin(h), np.cos(h), np.sin(e), np.cos(e)], axis=-1)
    if repeat != 1:
        feat = np.tile(feat, (1,) * (feat.ndim - 1) + (repeat,))
    return feat.astype(np.float32)


def view_angle_features(agent_heading: float, agent_elevation: float = 0.0) -> np.ndarray:
    """Angle features of the 36 view centres relative to the agent: ``[36, 4]``."""
    heading, elevation = view_angles(np.arange(NUM_VIEWS))
    return angle_feature(heading - agent_heading, elevation - agent_elevation)


def soon_angles(heading, elevation) -> tuple[float, float]:
    """An absolute direction in the units of SOON's box corners, as DUET writes its SOON predictions:
    ``(heading / 2pi mod 1, (elevation wrapped to (-pi, pi] + pi) / 2pi)``, both in [0, 1]."""
    return float(np.mod(heading, TWO_PI) / TWO_PI), float((wrap_angle(elevation) + math.pi) / TWO_PI)
