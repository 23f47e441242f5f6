"""Geometry and image layout of the demo's and the paper's figures (Figs. 2, 4 and 5), numpy only.

The adapters stage and render these in Blender; everything here is plain arrays: a mannequin of capsules
on the mapped bones of a pose (with a nose, so the head's turn shows), spheres and crosses for markers,
the floor disc, the support polygon's winding, the threat drawn a short time before its impact, the
orthographic camera that frames a figure's cells and the pasting of rendered tiles into one image.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .rig import RigModel
from .threat import Threat

Faces = list[tuple[int, ...]]

#: Capsule radii (metres for a 1.75 m character; scaled with the character's height) per role.
ROLE_RADIUS_M: dict[str, float] = {
    "pelvis": 0.095, "waist": 0.10, "back": 0.115, "neck": 0.045, "head": 0.095,
    "clavicle": 0.035, "shoulder": 0.048, "elbow": 0.040, "wrist": 0.036,
    "hip": 0.072, "knee": 0.052, "ankle": 0.036, "toe": 0.024,
}
_SPINE = ("pelvis", "waist", "back", "neck", "head")
#: The threat is drawn where it is this long before the impact (so faster threats are drawn farther out).
LEAD_S: float = 0.02
#: ... and the line behind it (its approach path) covers this much more time.
TRAIL_S: float = 0.08


# --------------------------------------------------------------------------------------------------------
# Meshes: capsules, spheres, crosses, the floor, polygons
# --------------------------------------------------------------------------------------------------------

def _capsule_template(seg: int, rings: int) -> tuple[np.ndarray, np.ndarray, Faces]:
    """Unit capsule: (V, 3) points on the unit sphere split at the equator, (V,) top flags, faces."""
    phis = np.concatenate([np.linspace(-np.pi / 2, 0.0, rings + 1)[1:],
                           np.linspace(0.0, np.pi / 2, rings + 1)[:-1]])
    top_ring = np.concatenate([np.zeros(rings, bool), np.ones(rings, bool)])
    ang = np.linspace(0.0, 2 * np.pi, seg, endpoint=False)
    pts = [np.array([[0.0, 0.0, -1.0]])]
    top = [np.array([False])]
    for phi, t in zip(phis, top_ring, strict=True):
        pts.append(np.column_stack([np.cos(phi) * np.cos(ang), np.cos(phi) * np.sin(ang),
                                    np.full(seg, np.sin(phi))]))
        top.append(np.full(seg, t))
    pts.append(np.array([[0.0, 0.0, 1.0]]))
    top.append(np.array([True]))
    faces: Faces = [(0, 1 + (i + 1) % seg, 1 + i) for i in range(seg)]
    n_rings = len(phis)
    for k in range(n_rings - 1):
        a, b = 1 + k * seg, 1 + (k + 1) * seg
        faces += [(a + i, a + (i + 1) % seg, b + (i + 1) % seg, b + i) for i in range(seg)]
    last, apex = 1 + (n_rings - 1) * seg, 1 + n_rings * seg
    faces += [(last + i, last + (i + 1) % seg, apex) for i in range(seg)]
    return np.concatenate(pts), np.concatenate(top), faces


_TEMPLATE = _capsule_template(18, 5)


def capsules(a: np.ndarray, b: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, Faces]:
    """Vertices (V, 3) and faces of capsules of radius ``r`` (N,) around segments ``a``-``b`` (N, 3).

    A zero-length segment gives a sphere.  Vectorised over the segments.
    """
    a, b = np.atleast_2d(np.asarray(a, float)), np.atleast_2d(np.asarray(b, float))
    r = np.broadcast_to(np.asarray(r, float), (len(a),))
    axis = b - a
    length = np.linalg.norm(axis, axis=1)
    z = np.where(length[:, None] > 1e-12, axis / np.maximum(length, 1e-300)[:, None], [0.0, 0.0, 1.0])
    helper = np.where(np.abs(z[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    x = np.cross(z, helper)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    unit_pts, top, faces = _TEMPLATE
    local = unit_pts[None] * r[:, None, None]                       # (N, V, 3)
    local[:, :, 2] += np.where(top[None], length[:, None], 0.0)
    basis = np.stack([x, y, z], axis=1)                              # (N, 3, 3): rows are the axes
    verts = a[:, None, :] + np.einsum("nvk,nkj->nvj", local, basis)
    nv = len(unit_pts)
    all_faces = [tuple(i + k * nv for i in f) for k in range(len(a)) for f in faces]
    return verts.reshape(-1, 3), all_faces


def uv_sphere(radius: float, seg: int = 16, rings: int = 8) -> tuple[list, Faces]:
    """Vertices and faces of a UV sphere of ``radius`` about the origin (poles on the z axis)."""
    verts = [(0.0, 0.0, -radius)]
    for k in range(1, rings):
        phi = -np.pi / 2 + np.pi * k / rings
        for i in range(seg):
            th = 2 * np.pi * i / seg
            verts.append((radius * np.cos(phi) * np.cos(th), radius * np.cos(phi) * np.sin(th),
                          radius * np.sin(phi)))
    verts.append((0.0, 0.0, radius))
    faces = [(0, 1 + (i + 1) % seg, 1 + i) for i in range(seg)]
    for k in range(rings - 2):
        a, b = 1 + k * seg, 1 + (k + 1) * seg
        faces += [(a + i, a + (i + 1) % seg, b + (i + 1) % seg, b + i) for i in range(seg)]
    top, last = len(verts) - 1, 1 + (rings - 2) * seg
    faces += [(last + i, last + (i + 1) % seg, top) for i in range(seg)]
    return verts, faces


def cross_bars(radius: float, thickness: float) -> tuple[list, Faces]:
    """Three orthogonal bars (a 3D cross) of half-length ``radius`` about the origin."""
    verts, faces = [], []
    for axis in range(3):
        half = np.full(3, thickness / 2)
        half[axis] = radius
        base = len(verts)
        for c in np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T:
            verts.append(tuple(c * half))
        faces += [tuple(base + i for i in f) for f in
                  ((0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3))]
    return verts, faces


def floor_disc(centre: np.ndarray, radius: float, z: float, rings: int = 6,
               seg: int = 48) -> tuple[np.ndarray, Faces]:
    """A flat disc of quads at height ``z`` (many small faces: Workbench shadows on one huge face show
    artefacts)."""
    ang = np.linspace(0.0, 2 * np.pi, seg, endpoint=False)
    rad = np.linspace(0.0, radius, rings + 1)[1:]
    verts = [np.array([[centre[0], centre[1], z]])]
    for r in rad:
        verts.append(np.column_stack([centre[0] + r * np.cos(ang), centre[1] + r * np.sin(ang),
                                      np.full(seg, z)]))
    faces: Faces = [(0, 1 + i, 1 + (i + 1) % seg) for i in range(seg)]
    for k in range(rings - 1):
        a, b = 1 + k * seg, 1 + (k + 1) * seg
        faces += [(a + i, b + i, b + (i + 1) % seg, a + (i + 1) % seg) for i in range(seg)]
    return np.concatenate(verts), faces


def polygon_face(xy_points: np.ndarray | Sequence[Sequence[float]], z: float, what: str = "a polygon"
                 ) -> tuple[list[tuple[float, float, float]], Faces]:
    """Vertices at height ``z`` and the one face of a flat polygon (e.g. the support polygon, Section IV),
    counter-clockwise seen from above so its normal points up.  ``xy_points``: (N, 2) corners in order,
    N >= 3 and finite (else a ValueError naming ``what``)."""
    pts = np.asarray(xy_points, dtype=float).reshape(-1, 2)
    if len(pts) < 3 or not np.isfinite(pts).all():
        raise ValueError(f"{what} needs at least 3 finite points, got {len(pts)}")
    area2 = np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    if area2 < 0:
        pts = pts[::-1]
    verts = [(float(x), float(y), float(z)) for x, y in pts]
    return verts, [tuple(range(len(verts)))]


def shade(color: Sequence[float], k: float) -> tuple[float, float, float, float]:
    """``color`` (RGB or RGBA) with its RGB scaled by ``k``; alpha kept (1 when not given)."""
    c = tuple(float(x) for x in color)
    return (c[0] * k, c[1] * k, c[2] * k, c[3] if len(c) > 3 else 1.0)


# --------------------------------------------------------------------------------------------------------
# The mannequin (Section III-B's skeleton points, Fig. 3)
# --------------------------------------------------------------------------------------------------------

def _role_chain(model: RigModel, role: str) -> list[int]:
    return [model.skeleton.index(b) for b in model.role_map.get(role, [])]


Segment = tuple[np.ndarray, np.ndarray, float]


def _limb_segments(pts: dict[str, np.ndarray], side: str, rad) -> list[Segment]:
    """One side's arm (clavicle to hand end) and leg (thigh, shin, heel to ball, toes) as capsules."""
    s = side
    segs: list[Segment] = []
    chain = [r for r in (f"clavicle_{s}", f"shoulder_{s}", f"elbow_{s}", f"wrist_{s}") if r in pts]
    for r0, r1 in zip(chain, chain[1:], strict=False):
        segs.append((pts[r0], pts[r1], rad(r0)))
    segs.append((pts[f"wrist_{s}"], pts[f"hand_{s}"], rad(f"wrist_{s}")))
    segs.append((pts[f"hip_{s}"], pts[f"knee_{s}"], rad(f"hip_{s}")))
    segs.append((pts[f"knee_{s}"], pts[f"ankle_{s}"], rad(f"knee_{s}")))
    foot_r, toe_r = rad(f"ankle_{s}"), rad(f"toe_{s}")
    up = np.array([0.0, 0.0, 1.0])
    heel = pts[f"heel_{s}"] + up * foot_r
    ball = pts[f"toe_{s}"] if f"toe_{s}" in pts else 0.5 * (heel + pts[f"toe_tip_{s}"])
    segs.append((pts[f"ankle_{s}"], heel, foot_r))
    segs.append((heel, ball + up * (foot_r - toe_r) * 0.5, foot_r))
    segs.append((ball, pts[f"toe_tip_{s}"] + up * toe_r, toe_r))
    return segs


def body_segments(model: RigModel, world: np.ndarray, nose_local: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, Segment | None]:
    """Capsules (a, b, radius; world units) of a mannequin on the mapped bones of one pose (B, 4, 4).

    The spine is a polyline through every pelvis, waist, back and neck bone up to the head joint; limbs
    go joint to joint (clavicle, upper arm, forearm, hand to its end; thigh, shin, heel to ball, toes);
    a bar across the hips; the head is a capsule from above the head joint toward the head top.  Returns
    also the nose (a, b, radius) when ``nose_local`` (the facing direction in the head bone's frame) is given.
    """
    scale = model.height_m / 1.75 / model.metres_per_unit          # metres of a 1.75 m body -> units
    pts = {k: v[0] for k, v in model.points(world[None]).items()}
    heads = world[:, :3, 3]
    segs: list[Segment] = []

    def rad(role: str) -> float:
        base = role.rsplit("_", 1)[0] if role.endswith(("_l", "_r")) else role
        return ROLE_RADIUS_M[base] * scale

    spine = [(heads[i], r) for r in _SPINE[:-1] for i in _role_chain(model, r)]
    spine.append((pts["head"], "neck"))
    for (p, role), (q, _) in zip(spine, spine[1:], strict=False):
        segs.append((p, q, rad(role)))
    for s in "lr":
        segs += _limb_segments(pts, s, rad)
    segs.append((pts["hip_l"], pts["hip_r"], rad("pelvis") * 0.85))
    head, top = pts["head"], pts["head_top"]
    hr = rad("head")
    ax = top - head
    hl = float(np.linalg.norm(ax))
    ax = ax / hl if hl > 0 else np.array([0.0, 0.0, 1.0])
    centre_lo = head + ax * max(hr * 0.9, 0.45 * hl - 0.25 * hr)
    centre_hi = head + ax * max(hr * 0.9, hl - hr)
    segs.append((centre_lo, centre_hi, hr))
    a = np.array([s[0] for s in segs])
    b = np.array([s[1] for s in segs])
    r = np.array([s[2] for s in segs])
    nose = None
    if nose_local is not None:
        hb = model.skeleton.index(model.role_map["head"][0])
        d = world[hb, :3, :3] @ nose_local
        d /= max(np.linalg.norm(d), 1e-300)
        c = 0.5 * (centre_lo + centre_hi)
        nose = (c + d * hr * 0.75, c + d * hr * 1.25, 0.28 * hr)
    return a, b, r, nose


def nose_direction(model: RigModel, world: np.ndarray) -> np.ndarray:
    """The character's facing on one pose (B, 4, 4) in the head bone's frame: the nose of the mannequin."""
    facing, _ = model.frame(world[None])
    hb = model.skeleton.index(model.role_map["head"][0])
    rot = world[hb, :3, :3]
    return np.linalg.solve(rot, facing[0])


# --------------------------------------------------------------------------------------------------------
# Threats and the camera
# --------------------------------------------------------------------------------------------------------

def rotation_z(angle_deg: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_deg`` about the vertical (+ = counter-clockwise seen from above)."""
    c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def threat_geometry(t: Threat, lead_s: float = LEAD_S, trail_s: float = TRAIL_S
                    ) -> tuple[np.ndarray, float, np.ndarray]:
    """(centre, radius, trail end) in world units: where ``t`` is ``lead_s`` before the impact (ballistic,
    :meth:`.threat.Threat.state_before`) and where it was ``trail_s`` earlier still."""
    st = t.state_before(np.array([lead_s, lead_s + trail_s])).position_units()
    return st[0], t.radius / t.metres_per_unit, st[1]


@dataclass(frozen=True)
class OrthoView:
    """An orthographic camera: its world matrix (columns right, up, backward, position), the ortho scale
    (world units of the image height), its distance to the nearest framed point and its far clip."""

    matrix: np.ndarray
    scale: float
    distance: float
    clip_end: float


def ortho_view(forward: np.ndarray, points: np.ndarray, aspect: float, mpu: float, caption_frac: float,
               margin: float = 0.06) -> OrthoView:
    """The orthographic camera looking along ``forward`` that frames ``points`` (world units) in an image
    of ``aspect`` (width / height), leaving ``caption_frac`` of the height free at the top for a caption
    and ``margin`` on every side; the geometry's bottom sits on the bottom margin."""
    f = forward / np.linalg.norm(forward)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    pts = np.asarray(points, float)
    px, py, pz = pts @ right, pts @ up, pts @ f
    width, height = np.ptp(px), np.ptp(py)
    usable = 1.0 - caption_frac - 2 * margin
    scale = max(height / usable, width / aspect / (1.0 - 2 * margin))
    cx = 0.5 * (px.min() + px.max())
    cy = py.min() - margin * scale + 0.5 * scale
    depth = np.ptp(pz)
    dist = depth + 10.0 / mpu
    centre = cx * right + cy * up + (pz.min() - dist) * f
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = right, up, -f, centre
    return OrthoView(matrix=m, scale=float(scale), distance=float(dist),
                     clip_end=float(dist + depth + 50.0 / mpu))


# --------------------------------------------------------------------------------------------------------
# Pasting rendered tiles
# --------------------------------------------------------------------------------------------------------

def compose_grid(tiles: dict[tuple[int, int], np.ndarray], gap: int = 6, split_after: int | None = 0,
                 split_gap: int = 18, background: Sequence[int] = (255, 255, 255)) -> np.ndarray:
    """Paste equally sized tiles at (row, col) into one (H, W, 3) image (empty places stay ``background``).

    A wider gap with a thin grey rule follows column ``split_after`` (the origination column of Fig. 4).
    """
    if not tiles:
        raise ValueError("compose_grid needs at least one tile")
    h, w = next(iter(tiles.values())).shape[:2]
    rows = 1 + max(r for r, _ in tiles)
    cols = 1 + max(c for _, c in tiles)
    x0 = [c * (w + gap) + ((split_gap - gap) if split_after is not None and c > split_after else 0)
          for c in range(cols)]
    width = x0[cols - 1] + w
    height = rows * h + (rows - 1) * gap
    img = np.empty((height, width, 3), np.uint8)
    img[...] = np.asarray(background, np.uint8)
    for (r, c), t in tiles.items():
        if t.shape[:2] != (h, w):
            raise ValueError(f"tile {(r, c)} is {t.shape[:2]}, expected {(h, w)}")
        img[r * (h + gap): r * (h + gap) + h, x0[c]: x0[c] + w] = t[..., :3]
    if split_after is not None and split_after + 1 < cols:
        xr = x0[split_after] + w + (x0[split_after + 1] - x0[split_after] - w) // 2
        img[:, xr - 1: xr + 1] = 170
    return img


def side_by_side(tiles: Sequence[np.ndarray], gap: int = 4,
                 background: Sequence[int] = (255, 255, 255)) -> np.ndarray:
    """Tiles of any size pasted left to right, top-aligned, ``gap`` pixels apart, into one (H, W, 3) image."""
    if not tiles:
        raise ValueError("side_by_side needs at least one tile")
    height = max(t.shape[0] for t in tiles)
    width = sum(t.shape[1] for t in tiles) + gap * (len(tiles) - 1)
    strip = np.empty((height, width, 3), dtype=np.uint8)
    strip[...] = np.asarray(background, dtype=np.uint8)[:3]
    x = 0
    for t in tiles:
        strip[: t.shape[0], x: x + t.shape[1]] = t[..., :3]
        x += t.shape[1] + gap
    return strip


def stacked(rows: Sequence[np.ndarray], gap: int = 8,
            background: Sequence[int] = (255, 255, 255)) -> np.ndarray:
    """Images of any size pasted top to bottom, left-aligned, ``gap`` pixels apart, into one (H, W, 3)."""
    if not rows:
        raise ValueError("stacked needs at least one image")
    # side_by_side on the transposed images: top-aligned there is left-aligned here
    return side_by_side([np.swapaxes(r, 0, 1) for r in rows], gap, background).swapaxes(0, 1).copy()


__all__ = ["LEAD_S", "ROLE_RADIUS_M", "TRAIL_S", "OrthoView", "body_segments", "capsules",
           "compose_grid", "cross_bars", "floor_disc", "nose_direction", "ortho_view", "polygon_face",
           "rotation_z", "shade", "side_by_side", "stacked", "threat_geometry", "uv_sphere"]
