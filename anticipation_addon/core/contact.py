"""Ground contact, planted feet and the support polygon (Sections III-B and IV).

Section III-B puts the character "into a stable posture with both feet planted on the ground" and
notes that with one foot planted "the support polygon is very small"; Section IV balances the
character by moving its projected centre of mass relative to that polygon (Fig. 5).  This module
gives each foot a few contact points, decides on each frame which feet are planted, and measures the
signed margin of the ground-projected COM to the convex hull of the planted feet.

Each foot carries five contact points (:data:`CONTACT_NAMES`) rigidly attached to its bones: heel
inner/outer and ball inner/outer ride on the ankle bone, the toe tip rides on the toe bone when the rig
has one.  They are built once from a standing pose (normally the rest pose) by
:func:`.rig.RigModel.build`.

Everything is in Blender units; thresholds are given in metres and m/s and converted with the rig's
metres per unit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .caches import remember

CONTACT_NAMES: tuple[str, ...] = ("heel_in", "heel_out", "ball_in", "ball_out", "toe_tip")
SIDES: tuple[str, ...] = ("l", "r")

#: A contact point counts as on the ground within this height of the floor (m).  On the seven real clips
#: the lowest point of a still foot (< 0.2 m/s) is within 3 cm of the estimated floor on half of the
#: frames and within 5 cm on 90 % of them (the Eyes, JAPAN sneak, which lifts its feet slowly: 7 cm).  A
#: swing foot skims the floor by 1-2 cm at mid-swing, but then moves at over 1 m/s: the speed test below
#: tells the two apart.
HEIGHT_TOL_M = 0.05
#: ... and is still when slower than this (m/s).  On the real walks a stance foot's points move at under
#: 0.2 m/s (capture jitter), a landing heel or a foot turning on its ball at up to 0.5 m/s, and a swing
#: foot that skims the floor at 1-5 m/s.
SPEED_TOL_M_S = 0.50
#: Planted/unplanted runs shorter than this (s) are flickers and take the state of their neighbours.
FLICKER_S = 0.025


@dataclass
class FootGeometry:
    """Contact points of one foot (Sections III-B, IV), rigidly attached to its bones.

    Attributes:
        side: ``"l"`` or ``"r"``.
        names: contact point names, :data:`CONTACT_NAMES` (heel inner/outer, ball inner/outer, toe tip).
        bones: (K,) skeleton index of the bone each point rides on (the ankle bone, the toe bone for the
            tip when the rig has one).
        offsets: (K, 3) each point in its bone's local frame (the frame of the bone's world matrix), so
            that its world position is ``world[bone] @ (offset, 1)``.
    """

    side: str
    names: tuple[str, ...]
    bones: np.ndarray
    offsets: np.ndarray

    def world(self, world: np.ndarray) -> np.ndarray:
        """(F, K, 3) world positions of the contact points from bone world matrices (F, B, 4, 4)."""
        return self.at(np.asarray(world, float)[:, self.bones])

    def at(self, m: np.ndarray) -> np.ndarray:
        """(F, K, 3) world positions of the contact points from their bones' world matrices (F, K, 4, 4)."""
        return np.einsum("fkij,kj->fki", m[..., :3, :3], self.offsets) + m[..., :3, 3]

    @classmethod
    def from_world_points(cls, side: str, bones: np.ndarray, points: np.ndarray,
                          pose: np.ndarray) -> FootGeometry:
        """Attach world points (K, 3) of a pose to bones (K,) whose world matrices are ``pose`` (B, 4, 4)."""
        bones = np.asarray(bones, int)
        inv = np.linalg.inv(np.asarray(pose, float)[bones])  # (K, 4, 4)
        ph = np.concatenate([np.asarray(points, float), np.ones((len(bones), 1))], axis=1)
        local = np.einsum("kij,kj->ki", inv, ph)[:, :3]
        return cls(side=side, names=CONTACT_NAMES, bones=bones, offsets=local)


def foot_points(world: np.ndarray, skel, feet: dict[str, FootGeometry]) -> dict[str, np.ndarray]:
    """Side -> (F, K, 3) world contact points of each foot from bone world matrices (F, B, 4, 4).

    ``world`` may be a :class:`.fk.ClipWorld`: then only the feet's bones are chained, on every frame.
    """
    lazy = hasattr(world, "of_bones")
    if not lazy:
        world = np.asarray(world, float)
        if world.ndim == 3:
            world = world[None]
    if skel is not None and world.shape[1] != len(skel):
        raise ValueError(f"world matrices are for {world.shape[1]} bones, the skeleton has {len(skel)}")
    if not lazy:
        return {s: g.world(world) for s, g in feet.items()}
    bones = np.unique(np.concatenate([g.bones for g in feet.values()]))
    m = world.of_bones(bones)
    return {s: g.at(m[:, np.searchsorted(bones, g.bones)]) for s, g in feet.items()}


def sole_heights(foot_pts: dict[str, np.ndarray]) -> np.ndarray:
    """(F, S) the lowest contact point of each foot on each frame (world Z)."""
    return np.stack([foot_pts[s][..., 2].min(axis=-1) for s in sorted(foot_pts)], axis=1)


def point_speeds(foot_pts: np.ndarray, fps: float) -> np.ndarray:
    """(F, K) speed (units/s) of each contact point, central differences over about 1/50 s."""
    p = np.asarray(foot_pts, float)
    n = len(p)
    if n < 2:
        return np.zeros(p.shape[:-1])
    k = max(1, int(round(0.02 * fps)))
    idx = np.arange(n)
    hi, lo = np.minimum(idx + k, n - 1), np.maximum(idx - k, 0)
    dt = (hi - lo) / float(fps)
    return np.linalg.norm(p[hi] - p[lo], axis=-1) / dt[:, None]


def ground_height(foot_pts: dict[str, np.ndarray], fps: float | None = None,
                  metres_per_unit: float | None = None, percentile: float = 5.0,
                  speed_tol_m_s: float = SPEED_TOL_M_S, speeds: dict[str, np.ndarray] | None = None) -> float:
    """Estimated floor height (world Z, Blender units) under a clip (Section III-B).

    With ``fps`` and ``metres_per_unit`` it is the median height of the lowest contact point of each
    foot over the frames where that point is still (slower than ``speed_tol_m_s``), and lies in the
    lowest half of the sole heights: where feet rest is the floor.  Without them, or when no point is
    ever still, it is the ``percentile`` (default 5th) of the feet's lowest points over the clip.
    ``speeds``: side -> :func:`point_speeds` of its points, when the caller has them.
    """
    lows = sole_heights(foot_pts)
    fallback = float(np.percentile(lows, percentile))
    if fps is None or metres_per_unit is None:
        return fallback
    still = []
    for s in sorted(foot_pts):
        p = foot_pts[s]
        k = p[..., 2].argmin(axis=-1)
        sp = (point_speeds(p, fps) if speeds is None else speeds[s])[np.arange(len(p)), k] * metres_per_unit
        z = p[np.arange(len(p)), k, 2]
        still.append(z[sp < speed_tol_m_s])
    z = np.concatenate(still)
    if len(z) == 0:
        return fallback
    z = z[z <= np.median(lows)]
    return float(np.median(z)) if len(z) else fallback


#: The floor under a foot on a frame is where the mocap rests that foot within this time (s) of it.
FLOOR_WINDOW_S: float = 0.5
#: ... over at least this many planted frames (the nearest ones when the window has fewer).
FLOOR_MIN_FRAMES: int = 5


def foot_floors(foot_pts: dict[str, np.ndarray], planted: dict[str, np.ndarray], ground: float,
                at: dict[str, int], fps: float) -> dict[str, float]:
    """Side -> the floor under each foot on frame ``at[side]`` (world Z, Blender units; Section III-B):
    where the mocap rests that foot then, the median of its lowest contact point over its planted frames
    within :data:`FLOOR_WINDOW_S` (or the :data:`FLOOR_MIN_FRAMES` nearest); ``ground`` for a foot never
    planted.

    One floor (:func:`ground_height`) is the clip's, but a capture's floor is seldom a level plane: a
    standing foot rests 2-4 cm higher at one end of a walk than at the other, and one mocap foot's
    joints sit a cm above the other's.  A foot put down is put where the mocap puts that foot, as the
    ``check`` instrument measures it.
    """
    out = {}
    for s, p in foot_pts.items():
        idx = np.flatnonzero(np.asarray(planted[s], bool)[:len(p)])
        if len(idx) == 0:
            out[s] = float(ground)
            continue
        k = int(at[s])
        near = idx[np.abs(idx - k) <= FLOOR_WINDOW_S * fps]
        if len(near) < FLOOR_MIN_FRAMES:
            near = idx[np.argsort(np.abs(idx - k), kind="stable")[:FLOOR_MIN_FRAMES]]
        out[s] = float(np.median(np.asarray(p, float)[near, :, 2].min(axis=-1)))
    return out


def _fill_short_runs(mask: np.ndarray, n: int) -> np.ndarray:
    """Flip runs (of either value) shorter than ``n`` frames to the value around them."""
    out = np.asarray(mask, bool).copy()
    if n <= 1 or len(out) < 3:
        return out
    for _ in range(2):  # first the short gaps, then the short islands
        change = np.flatnonzero(np.diff(out.astype(np.int8))) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [len(out)]])
        for a, b in zip(starts, ends, strict=True):
            if b - a < n and a > 0 and b < len(out):
                out[a:b] = out[a - 1]
    return out


def planted_feet(foot_pts: dict[str, np.ndarray], fps: float, metres_per_unit: float,
                 ground: float | None = None, height_tol_m: float = HEIGHT_TOL_M,
                 speed_tol_m_s: float = SPEED_TOL_M_S, flicker_s: float = FLICKER_S,
                 speeds: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Side -> (F,) bool: is the foot planted on each frame (Sections III-B, IV).

    A foot is planted when at least one of its contact points is within ``height_tol_m`` (default
    5 cm) of the floor and moves slower than ``speed_tol_m_s`` (default 0.5 m/s) at the same time.
    Runs shorter than ``flicker_s`` (0.025 s: one frame at 30 fps, three at 120 fps) are smoothed away.
    ``ground`` defaults to :func:`ground_height`; ``speeds`` as there.
    """
    if not metres_per_unit > 0:
        raise ValueError(f"metres per unit must be positive, not {metres_per_unit}")
    if ground is None:
        ground = ground_height(foot_pts, fps, metres_per_unit, speeds=speeds)
    h_tol = height_tol_m / metres_per_unit
    v_tol = speed_tol_m_s / metres_per_unit
    n = max(1, int(round(flicker_s * fps)) + 1)
    out = {}
    for s, p in foot_pts.items():
        near = p[..., 2] - ground < h_tol
        slow = (point_speeds(p, fps) if speeds is None else speeds[s]) < v_tol
        out[s] = _fill_short_runs((near & slow).any(axis=-1), n)
    return out


def _monotone_chain(pts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """Andrew's monotone chain: the CCW hull of a few sorted, distinct 2-D points (collinear ones dropped)."""

    def cross(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for q in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], q) <= 0:
            lower.pop()
        lower.append(q)
    upper: list[tuple[float, float]] = []
    for q in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], q) <= 0:
            upper.pop()
        upper.append(q)
    return lower[:-1] + upper[:-1]


#: Up to this many points the hull is built by :func:`_monotone_chain` (Qhull's set-up cost dominates
#: for the 5-10 contact points of a frame, and the polygon is built on every frame of a clip); above it,
#: by scipy's ``ConvexHull``.  The tests check both give the same polygon.
SMALL_HULL: int = 64


def _hull_ccw(xy: np.ndarray) -> np.ndarray:
    """Convex hull (N, 2) of points, counter-clockwise; a segment or a point when they are degenerate."""
    xy = np.asarray(xy, float)
    if len(xy) <= SMALL_HULL:
        pts = sorted(set(map(tuple, xy.round(12).tolist())))
        if len(pts) <= 2:
            return np.array(pts, float).reshape(-1, 2)
        hull = _monotone_chain(pts)
        if len(hull) >= 3:
            return np.array(hull, float)
        xy = np.array(pts, float)
    else:
        xy = np.unique(xy.round(12), axis=0)
        if len(xy) <= 2:
            return xy
        try:
            hull = ConvexHull(xy)
            return xy[hull.vertices]  # scipy orders 2-D hull vertices counter-clockwise
        except QhullError:
            pass
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)  # collinear points: the longest segment
    i, j = np.unravel_index(d.argmax(), d.shape)
    return xy[[i, j]]


def support_points(foot_pts: dict[str, np.ndarray], planted: dict[str, np.ndarray], frame: int,
                   ground: float | None = None, max_height: float | None = None) -> np.ndarray:
    """(N, 3) contact points of the feet planted on ``frame``.

    With ``ground`` and ``max_height`` (Blender units) only the points of a planted foot lower than
    ``ground + max_height`` count (a heel already lifted does not support); a planted foot always keeps
    at least its lowest point.
    """
    pts = []
    for s in sorted(foot_pts):
        if not bool(planted[s][frame]):
            continue
        p = foot_pts[s][frame]
        if ground is not None and max_height is not None:
            keep = p[:, 2] < ground + max_height
            keep[p[:, 2].argmin()] = True
            p = p[keep]
        pts.append(p)
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def support_polygon(foot_pts: dict[str, np.ndarray], planted: dict[str, np.ndarray], frame: int,
                    ground: float | None = None, max_height: float | None = None) -> np.ndarray:
    """(N, 2) the support polygon on ``frame`` (Section IV, Fig. 5), counter-clockwise.

    The convex hull (scipy's ``ConvexHull``) of the planted feet's contact points projected on the
    ground plane; (0, 2) when no foot is planted.  See :func:`support_points` for ``ground`` and
    ``max_height``.
    """
    pts = support_points(foot_pts, planted, frame, ground, max_height)
    if len(pts) == 0:
        return np.zeros((0, 2))
    return _hull_ccw(pts[:, :2])


def support_polygons(foot_pts: dict[str, np.ndarray], planted: dict[str, np.ndarray],
                     ground: float | None = None, max_height: float | None = None,
                     frames: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`support_polygon` on every frame at once (Section IV, Fig. 5): (F, N, 2) padded polygons
    and (F,) vertex counts; each polygon CCW from its lexicographically smallest vertex (as the per-frame
    hull gives it), padded by repeating its last vertex.

    The points of a frame are few (five per planted foot), so every point is tested against every other
    in one batch: a point is a hull vertex when the directions to all the others leave a gap wider than
    a half turn, and the vertices go counter-clockwise in the order of their directions from the
    smallest point.  The polygons are the per-frame hulls' vertex for vertex; frames where rounding could
    decide (a point on, or within rounding of, the line of a hull edge; two points the same after the
    hull's rounding) take the per-frame hull.  ``frames`` defaults to the length of the feet's arrays.
    """
    sides = sorted(foot_pts)
    n_f = int(frames) if frames is not None else (len(foot_pts[sides[0]]) if sides else 0)
    pts = [np.asarray(foot_pts[s], float)[:n_f] for s in sides]
    if not sides or sum(p.shape[1] for p in pts) > SMALL_HULL:
        return _pad_polygons([support_polygon(foot_pts, planted, f, ground, max_height) for f in range(n_f)])
    keeps = []
    for s, p in zip(sides, pts, strict=True):
        keep = np.repeat(np.asarray(planted[s], bool)[:n_f, None], p.shape[1], axis=1)
        if ground is not None and max_height is not None and p.shape[1]:
            low = p[..., 2] < ground + max_height
            low[np.arange(n_f), p[..., 2].argmin(axis=1)] = True      # a planted foot keeps its lowest
            keep &= low
        keeps.append(keep)
    xy = np.concatenate(pts, axis=1)[..., :2].round(12)       # (F, M, 2), as the per-frame hull rounds
    valid = np.concatenate(keeps, axis=1)
    m = xy.shape[1]
    if m == 0:
        return np.zeros((n_f, 0, 2)), np.zeros(n_f, int)
    n = valid.sum(axis=1)
    x, y = xy[..., 0], xy[..., 1]
    # ang[f, i, j]: the direction from point i to point j of frame f (the supporting points only).
    dx, dy = x[:, None, :] - x[:, :, None], y[:, None, :] - y[:, :, None]
    pair = valid[:, None, :] & valid[:, :, None] & ~np.eye(m, dtype=bool)
    same = np.any(pair & (dx == 0.0) & (dy == 0.0), axis=(1, 2))
    ang = np.arctan2(dy, dx)
    ang[~pair] = 10.0                                          # after every direction
    # Each point's directions sorted, closed by the first a turn later, and the widest gap between them.
    srt = np.sort(ang, axis=2)
    srt = np.where(np.arange(m) >= (n - 1)[:, None, None], srt[..., :1] + 2.0 * np.pi, srt)
    width = np.diff(srt, axis=2).max(axis=2, initial=0.0)      # (F, M)
    vertex = valid & ((width > np.pi) | (n <= 2)[:, None])
    unsure = np.any(valid & (np.abs(width - np.pi) <= 1e-9), axis=1) & (n >= 3)
    counts = vertex.sum(axis=1)
    slow = same | unsure | ((n >= 3) & (counts < 3))
    # The smallest point (x, then y) first, then the other vertices by their direction from it.
    xm = np.where(valid, x, np.inf)
    start = np.argmin(np.where(xm == xm.min(axis=1, keepdims=True), y, np.inf), axis=1)
    rows = np.arange(n_f)
    key = np.where(vertex, ang[rows, start], np.inf)
    key[rows, start] = -np.inf
    order = np.argsort(key, axis=1)
    counts[slow] = 0
    width_all = max(int(counts.max(initial=0)), m if slow.any() else 0)
    cols = np.minimum(np.arange(width_all)[None, :], np.maximum(counts - 1, 0)[:, None])
    pad = xy[rows[:, None], np.take_along_axis(order, np.minimum(cols, m - 1), axis=1)]
    pad[counts == 0] = 0.0
    for f in np.flatnonzero(slow):
        poly = support_polygon(foot_pts, planted, int(f), ground, max_height)
        counts[f] = len(poly)
        pad[f] = poly[-1] if len(poly) else 0.0
        pad[f, :len(poly)] = poly
    return np.ascontiguousarray(pad[:, :int(counts.max(initial=0))]), counts


def _pad_polygons(polys: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(F, N, 2) polygons padded by repeating their last vertex, and (F,) vertex counts."""
    counts = np.array([len(q) for q in polys], int)
    pad = np.zeros((len(polys), int(counts.max(initial=0)), 2))
    for f, q in enumerate(polys):
        if len(q):
            pad[f, :len(q)] = q
            pad[f, len(q):] = q[-1]
    return pad, counts


def padded_margins(xy: np.ndarray, polys: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(F,) :func:`support_margin` of points (F, 2) to padded polygons (F, N, 2) with ``counts`` vertices
    (as :func:`support_polygons` gives them; NaN where a count is 0)."""
    return _margins(np.asarray(xy, float)[:, :2], polys, np.asarray(counts, int))


def _margins(p: np.ndarray, polys: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Signed margins (F,) of points (F, 2) to padded CCW polygons (F, N, 2) with ``counts`` vertices."""
    f, nmax = polys.shape[:2]
    out = np.full(f, np.nan)
    if nmax == 0:
        return out
    idx = np.arange(nmax)
    # Pad each polygon by repeating its last vertex; the next vertex of the last real one is the first.
    last = np.maximum(counts - 1, 0)
    cur = np.minimum(idx[None, :], last[:, None])
    nxt = np.where(idx[None, :] >= last[:, None], 0, idx[None, :] + 1)
    rows = np.arange(f)[:, None]
    a, b = polys[rows, cur], polys[rows, nxt]  # (F, N, 2)
    e = b - a
    w = p[:, None, :] - a
    ee = np.sum(e * e, axis=-1)
    t = np.divide(np.sum(w * e, axis=-1), ee, out=np.zeros_like(ee), where=ee > 0).clip(0.0, 1.0)
    dist = np.linalg.norm(w - t[..., None] * e, axis=-1).min(axis=1)
    cross = e[..., 0] * w[..., 1] - e[..., 1] * w[..., 0]
    inside = (cross >= -1e-12 * np.maximum(ee, 1.0)).all(axis=1) & (counts >= 3)
    out = np.where(inside, dist, -dist)
    out[counts == 0] = np.nan
    return out


def support_margin(com_xy: np.ndarray, polygon: np.ndarray) -> float:
    """Signed distance of a ground point (2,) to a CCW polygon (N, 2), in the same units (Section IV).

    Positive inside (the distance to the nearest edge), negative outside (minus the distance to the
    polygon), zero on the boundary; a one- or two-point "polygon" (a point, a segment) has no inside.
    NaN when the polygon is empty (no foot planted).
    """
    poly = np.asarray(polygon, float).reshape(-1, 2)
    p = np.asarray(com_xy, float).reshape(1, 2)
    return float(_margins(p, poly[None], np.array([len(poly)]))[0])


def support_margins(com_xy: np.ndarray, foot_pts: dict[str, np.ndarray], planted: dict[str, np.ndarray],
                    ground: float | None = None, max_height: float | None = None) -> np.ndarray:
    """(F,) :func:`support_margin` of the ground-projected COM (F, 2) on every frame (Section IV).

    NaN on frames with no planted foot.  Hulls and distances are vectorised over the frames
    (:func:`support_polygons`).
    """
    com_xy = np.asarray(com_xy, float)[:, :2]
    return padded_margins(com_xy, *support_polygons(foot_pts, planted, ground, max_height, len(com_xy)))


_SHRUNK: dict[tuple[bytes, float], tuple[np.ndarray, np.ndarray, np.ndarray | None]] = {}


def _shrunk_polygon(poly: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Inward edge normals (N, 2), offsets (N,) and vertices (M, 2) of ``poly`` shrunk by ``margin``
    (``None`` when the margin swallows it), cached: a frame's support polygon is the same for every threat."""
    key = (poly.tobytes(), float(margin))
    hit = _SHRUNK.get(key)
    if hit is not None:
        return hit
    e = np.roll(poly, -1, axis=0) - poly
    n_in = np.stack([-e[:, 1], e[:, 0]], axis=1)
    n_in /= np.maximum(np.linalg.norm(n_in, axis=1, keepdims=True), 1e-300)
    off = np.sum(n_in * poly, axis=1) + margin                   # n . x >= off inside the shrunk polygon
    # Vertices of the shrunk polygon: intersections of consecutive offset lines (2x2 systems in closed form).
    prev = np.roll(np.arange(len(poly)), 1)
    a0, a1 = n_in[prev], n_in           # each system: [n_prev; n_i] x = [off_prev; off_i]
    det = a0[:, 0] * a1[:, 1] - a0[:, 1] * a1[:, 0]
    ok = np.abs(det) >= 1e-12
    rhs0, rhs1 = off[prev], off
    verts = np.stack([(rhs0 * a1[:, 1] - a0[:, 1] * rhs1), (a0[:, 0] * rhs1 - rhs0 * a1[:, 0])], axis=1)
    verts = verts[ok] / det[ok, None]
    if len(verts) < 3 or not np.all(verts @ n_in.T >= off[None] - 1e-9 * max(1.0, np.abs(off).max())):
        verts = None    # the margin swallows the polygon
    for a in (n_in, off, verts):
        if a is not None:
            a.flags.writeable = False
    return remember(_SHRUNK, key, (n_in, off, verts), 64)


def clamp_into_polygon(p: np.ndarray, poly: np.ndarray, margin: float) -> np.ndarray:
    """The point of the convex CCW polygon shrunk by ``margin`` nearest to ``p`` (2,); ``p`` if inside."""
    poly = np.asarray(poly, float)
    p = np.asarray(p, float)
    if len(poly) < 3:
        return poly.mean(axis=0) if len(poly) else p
    n_in, off, verts = _shrunk_polygon(poly, margin)
    if np.all(n_in @ p >= off - 1e-12):
        return p
    if verts is None:
        return poly.mean(axis=0)  # the margin swallows the polygon: use its centre
    # The nearest point of the shrunk polygon's boundary.
    va, vb = verts, np.roll(verts, -1, axis=0)
    ab = vb - va
    t = np.clip(np.sum((p - va) * ab, axis=1) / np.maximum(np.sum(ab * ab, axis=1), 1e-300), 0.0, 1.0)
    q = va + t[:, None] * ab
    return q[int(np.argmin(np.linalg.norm(p - q, axis=1)))]
