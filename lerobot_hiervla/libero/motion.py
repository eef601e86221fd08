"""Geometry and motion primitives of the scripted LIBERO expert (no simulator state of their own).

Units: metres and radians in the MuJoCo world frame; rotations are 3x3 matrices or world-frame axis-angle.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np


# ----------------------------------------------------------------------------- geometry helpers
def body_aabb(sim, body_name_or_id) -> tuple[np.ndarray, np.ndarray]:
    """World-frame axis-aligned box (lo (3,), hi (3,)) of every collision geom under a body subtree."""
    model, data = sim.model, sim.data
    bid = body_name_or_id if isinstance(body_name_or_id, (int, np.integer)) else model.body_name2id(body_name_or_id)
    # Geoms of the body and all its descendants: walk parents up from each geom's body.
    parents = model.body_parentid
    los, his = [], []
    for g in range(model.ngeom):
        b = model.geom_bodyid[g]
        while b != bid and b != 0:
            b = parents[b]
        if b != bid:
            continue
        # Visual-only geoms (contype = conaffinity = 0) can be much larger than the collision shape.
        if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
            continue
        c, h = model.geom_aabb[g][:3], model.geom_aabb[g][3:]
        R = data.geom_xmat[g].reshape(3, 3)
        centre = data.geom_xpos[g] + R @ c
        half = np.abs(R) @ h
        los.append(centre - half)
        his.append(centre + half)
    if not los:  # no collision geom: fall back to the body origin
        p = data.body_xpos[bid].copy()
        return p - 0.02, p + 0.02
    return np.min(los, axis=0), np.max(his, axis=0)


def rot_error(R_target: np.ndarray, R_cur: np.ndarray) -> np.ndarray:
    """World-frame axis-angle (3,) rotating R_cur onto R_target (radians)."""
    R = R_target @ R_cur.T
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-8:  # angle ~ pi: pick the axis from the symmetric part
        w, v = np.linalg.eigh((R + np.eye(3)) / 2.0)
        axis = v[:, -1]
        n = 1.0
    return axis / n * angle


def rotz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


# ----------------------------------------------------------------------------- phases
@dataclass
class Phase:
    """One motion segment. `target()` -> EEF goal (3,) in metres, re-evaluated each step."""

    name: str
    target: Callable[[], np.ndarray] | None  # None: hold the position at phase start
    gripper: float
    speed: float = 0.25  # m/s along the straight line
    steps: int = 0  # fixed duration (grip/pause phases); 0 = duration from distance / speed
    tol: float = 0.01  # metres: a move ends once within tol after its nominal duration
    timeout: int = 40  # extra steps allowed beyond the nominal duration
    yaw: float | None = None  # EEF yaw goal (radians, about world z) relative to the start orientation
    on_start: Callable[[], None] | None = None
    _start: np.ndarray | None = field(default=None, repr=False)
    _t: int = 0
    _T: int = 1
    _stall: int = 0
