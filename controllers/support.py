"""The support region S of the ZMP constraint (5) and its projection (10).

S is the support sole's rectangle in single support and the convex hull of both soles in
double support, on the ground plane z = 0. ``nearest_point`` is eq. (10):
``ref p_Z = argmin_{s in S} |s - p~_Z|``.
"""

from __future__ import annotations

import functools
import math
from enum import StrEnum

import numpy as np


class Support(StrEnum):
    """What carries the robot: one sole (its side) or both (a str: recorded as its value)."""

    LEFT = "left"
    RIGHT = "right"
    DOUBLE = "double"


def sole_corners(center_xy: np.ndarray, yaw_rad: float, size_xy: tuple[float, float]) -> np.ndarray:
    """The 4 corners (4x2, counter-clockwise) of a sole rectangle on the ground."""
    half_x, half_y = size_xy[0] / 2, size_xy[1] / 2
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    x, y = float(center_xy[0]), float(center_xy[1])
    local = ((half_x, half_y), (-half_x, half_y), (-half_x, -half_y), (half_x, -half_y))
    return np.array([(lx * c - ly * s + x, lx * s + ly * c + y) for lx, ly in local])


def convex_hull(points: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of 2-D points (Andrew's monotone chain)."""
    pts = sorted(map(tuple, np.asarray(points, dtype=float).tolist()))  # Python floats: 5x faster here
    if len(pts) <= 2:
        return np.array(pts)

    def cross(o: tuple, a: tuple, b: tuple) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple] = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list[tuple] = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1])


def support_polygon(
    support: str,
    left_xy: np.ndarray,
    left_yaw_rad: float,
    right_xy: np.ndarray,
    right_yaw_rad: float,
    sole_size_xy: tuple[float, float],
) -> np.ndarray:
    """Counter-clockwise vertices of S for the given support phase (read-only: computed
    once for where the soles are, not every cycle; the same array while they stay)."""
    size = (float(sole_size_xy[0]), float(sole_size_xy[1]))
    if support == Support.LEFT:
        return _single_support(float(left_xy[0]), float(left_xy[1]), float(left_yaw_rad), size)
    if support == Support.RIGHT:
        return _single_support(float(right_xy[0]), float(right_xy[1]), float(right_yaw_rad), size)
    if support == Support.DOUBLE:
        left_x, left_y = (float(v) for v in left_xy[:2])
        right_x, right_y = (float(v) for v in right_xy[:2])
        return _double_support_hull(
            left_x, left_y, float(left_yaw_rad), right_x, right_y, float(right_yaw_rad), size
        )
    raise ValueError(f"support must be 'left', 'right' or 'double', got {support!r}")


@functools.lru_cache(maxsize=8)
def _single_support(x: float, y: float, yaw_rad: float, size: tuple[float, float]) -> np.ndarray:
    corners = sole_corners(np.array([x, y]), yaw_rad, size)
    corners.setflags(write=False)
    return corners


@functools.lru_cache(maxsize=8)
def _double_support_hull(
    left_x: float,
    left_y: float,
    left_yaw_rad: float,
    right_x: float,
    right_y: float,
    right_yaw_rad: float,
    size: tuple[float, float],
) -> np.ndarray:
    left = sole_corners(np.array([left_x, left_y]), left_yaw_rad, size)
    hull = convex_hull(np.vstack([left, sole_corners(np.array([right_x, right_y]), right_yaw_rad, size)]))
    hull.setflags(write=False)
    return hull


def contains(polygon: np.ndarray, point: np.ndarray, tolerance: float = 1e-9) -> bool:
    """True if ``point`` lies in the convex counter-clockwise ``polygon`` (or on its border)."""
    # in Python floats: numpy's per-call cost on a few 2-vectors is many times the arithmetic
    px, py = float(point[0]), float(point[1])
    vertices = polygon.tolist()
    for (ax, ay), (bx, by) in zip(vertices, vertices[1:] + vertices[:1], strict=True):
        if (bx - ax) * (py - ay) - (by - ay) * (px - ax) < -tolerance:
            return False
    return True


def _nearest_on_boundary(polygon: np.ndarray, px: float, py: float) -> tuple[float, float, float]:
    """The point of the polygon's boundary nearest to (px, py), and its squared distance."""
    vertices = polygon.tolist()
    best, best_d2 = (px, py), math.inf
    for (ax, ay), (bx, by) in zip(vertices, vertices[1:] + vertices[:1], strict=True):
        abx, aby = bx - ax, by - ay
        t = ((px - ax) * abx + (py - ay) * aby) / max(abx * abx + aby * aby, 1e-300)
        t = min(max(t, 0.0), 1.0)
        cx, cy = ax + t * abx, ay + t * aby
        d2 = (px - cx) * (px - cx) + (py - cy) * (py - cy)
        if d2 < best_d2:
            best, best_d2 = (cx, cy), d2
    return best[0], best[1], best_d2


def nearest_point(polygon: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Eq. (10): the point of the convex polygon nearest to ``point`` (itself if inside)."""
    px, py = float(point[0]), float(point[1])
    if contains(polygon, point):
        return np.array([px, py])
    cx, cy, _ = _nearest_on_boundary(polygon, px, py)
    return np.array([cx, cy])


def edge_margin(polygon: np.ndarray, point: np.ndarray) -> float:
    """How far ``point`` is inside the convex polygon, to its nearest edge (m; negative
    outside): the margin a centre of pressure keeps from tipping over that edge."""
    px, py = float(point[0]), float(point[1])
    distance = math.sqrt(_nearest_on_boundary(polygon, px, py)[2])
    return distance if contains(polygon, point) else -distance
