"""The support region S of the ZMP constraint (5) and its projection (10).

S is the support sole's rectangle in single support and the convex hull of both soles in
double support, on the ground plane z = 0. ``nearest_point`` is eq. (10):
``ref p_Z = argmin_{s in S} |s - p~_Z|``.
"""

from __future__ import annotations

import math

import numpy as np

SUPPORT_LEFT, SUPPORT_RIGHT, SUPPORT_DOUBLE = "left", "right", "double"


def sole_corners(center_xy: np.ndarray, yaw_rad: float, size_xy: tuple[float, float]) -> np.ndarray:
    """The 4 corners (4x2, counter-clockwise) of a sole rectangle on the ground."""
    half_x, half_y = size_xy[0] / 2, size_xy[1] / 2
    local = np.array([[half_x, half_y], [-half_x, half_y], [-half_x, -half_y], [half_x, -half_y]])
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return local @ np.array([[c, s], [-s, c]]) + center_xy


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
    """Counter-clockwise vertices of S for the given support phase."""
    if support == SUPPORT_LEFT:
        return sole_corners(left_xy, left_yaw_rad, sole_size_xy)
    if support == SUPPORT_RIGHT:
        return sole_corners(right_xy, right_yaw_rad, sole_size_xy)
    if support == SUPPORT_DOUBLE:
        left = sole_corners(left_xy, left_yaw_rad, sole_size_xy)
        both = np.vstack([left, sole_corners(right_xy, right_yaw_rad, sole_size_xy)])
        return convex_hull(both)
    raise ValueError(f"support must be 'left', 'right' or 'double', got {support!r}")


def contains(polygon: np.ndarray, point: np.ndarray, tolerance: float = 1e-9) -> bool:
    """True if ``point`` lies in the convex counter-clockwise ``polygon`` (or on its border)."""
    edges = _next_vertices(polygon) - polygon
    rel = np.asarray(point, dtype=float)[:2] - polygon
    return bool((edges[:, 0] * rel[:, 1] - edges[:, 1] * rel[:, 0] >= -tolerance).all())


def _next_vertices(polygon: np.ndarray) -> np.ndarray:
    """Each vertex's successor (np.roll(polygon, -1, axis=0), a few times cheaper)."""
    return np.concatenate((polygon[1:], polygon[:1]))


def nearest_point(polygon: np.ndarray, point: np.ndarray) -> np.ndarray:
    """Eq. (10): the point of the convex polygon nearest to ``point`` (itself if inside)."""
    p = np.asarray(point, dtype=float)[:2]
    if contains(polygon, p):
        return p.copy()
    best, best_d2 = p, np.inf
    for a, b in zip(polygon, _next_vertices(polygon), strict=True):
        ab = b - a
        t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-300), 0.0, 1.0))
        candidate = a + t * ab
        d2 = float(np.dot(p - candidate, p - candidate))
        if d2 < best_d2:
            best, best_d2 = candidate, d2
    return best
