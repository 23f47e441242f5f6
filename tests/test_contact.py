"""Ground contact, planted feet and support polygon (Sections III-B and IV) on the real clips."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import CLIPS, import_clip
from hypothesis import given, settings
from hypothesis import strategies as st
from test_body import WALKS, clip, longest_run, walking_frames

from anticipation_addon.core.contact import (
    CONTACT_NAMES,
    _fill_short_runs,
    planted_feet,
    support_margin,
    support_margins,
    support_polygon,
    support_polygons,
)
from anticipation_addon.core.rig import rest_world

SQUARE = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])  # CCW


# ------------------------------------------------------------------------------------------------
# Signed margin


@pytest.mark.parametrize(("point", "expected"), [
    ((1.0, 1.0), 1.0),          # centre: 1 to every edge
    ((0.5, 1.2), 0.5),          # inside, nearest edge x = 0
    ((1.9, 0.3), 0.1),          # inside, nearest edge x = 2
    ((2.0, 1.0), 0.0),          # on an edge
    ((0.0, 0.0), 0.0),          # on a corner
    ((3.0, 1.0), -1.0),         # outside, beside an edge
    ((1.0, -0.25), -0.25),
    ((3.0, 3.0), -np.sqrt(2.0)),  # outside, nearest a corner
    ((-1.0, -2.0), -np.sqrt(5.0)),
])
def test_square_margin(point, expected):
    assert support_margin(np.array(point), SQUARE) == pytest.approx(expected, abs=1e-12)


def test_degenerate_polygons():
    assert np.isnan(support_margin(np.array([0.0, 0.0]), np.zeros((0, 2))))  # no support at all
    assert support_margin(np.array([3.0, 4.0]), np.array([[0.0, 0.0]])) == pytest.approx(-5.0)
    seg = np.array([[0.0, 0.0], [2.0, 0.0]])  # a line of support has no inside
    assert support_margin(np.array([1.0, 0.5]), seg) == pytest.approx(-0.5)
    assert support_margin(np.array([1.0, 0.0]), seg) == pytest.approx(0.0)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=3, max_size=12),
       st.tuples(st.floats(-8, 8), st.floats(-8, 8)))
def test_margin_matches_brute_force(pts, p):
    """Against densely sampled hull edges and scipy's own inside test (Delaunay)."""
    from scipy.spatial import Delaunay, QhullError

    pts = np.array(pts)
    feet = {"l": np.concatenate([pts, np.zeros((len(pts), 1))], axis=1)[None]}
    poly = support_polygon(feet, {"l": np.array([True])}, 0)
    m = support_margin(np.array(p), poly)
    if len(poly) >= 3:
        area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
        assert area > 0  # counter-clockwise
        t = np.linspace(0.0, 1.0, 2001)[:, None, None]
        dense = (poly[None] + t * (np.roll(poly, -1, axis=0) - poly)[None]).reshape(-1, 2)
        d = np.linalg.norm(dense - np.array(p), axis=1).min()
        spacing = np.linalg.norm(np.roll(poly, -1, axis=0) - poly, axis=1).max() / 2000
        assert -1e-9 <= d - abs(m) <= spacing  # sampled points are never nearer than the true edge
        try:
            inside = Delaunay(poly).find_simplex(np.array([p]))[0] >= 0
        except QhullError:
            return
        if abs(m) > 1e-6:
            assert (m > 0) == inside
    # Vectorised over frames: the same values.
    many = support_margins(np.array([p, p]), {"l": feet["l"].repeat(2, 0)}, {"l": np.array([True, True])})
    np.testing.assert_allclose(many, [m, m])


# ------------------------------------------------------------------------------------------------
# Planted feet


def test_flickers_are_smoothed():
    m = np.array([1, 1, 1, 0, 1, 1, 1, 1, 0, 0, 0, 0, 1, 0, 0, 0], bool)
    np.testing.assert_array_equal(_fill_short_runs(m, 2),
                                  [1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0])
    # Longer runs survive.
    np.testing.assert_array_equal(_fill_short_runs(m, 1), m)


def test_a_still_foot_on_the_floor_is_planted_a_lifted_or_moving_one_is_not():
    """Synthetic foot in metres (mpu = 1): rests, lifts 20 cm, slides on the floor at 1 m/s, rests."""
    fps = 100.0
    f = np.arange(200)
    base = np.array([[0, 0, 0], [0, 0.06, 0], [0.2, -0.01, 0], [0.2, 0.08, 0], [0.26, 0.03, 0]], float)
    pos = np.zeros((200, 3))
    pos[50:80, 2] = 0.2 * np.sin(np.pi * (f[50:80] - 50) / 30)  # a 20 cm lift
    pos[100:150, 0] = (f[100:150] - 100) / fps                  # slide along the floor at 1 m/s
    pos[150:, 0] = 0.5
    pts = {"l": base[None] + pos[:, None, :]}
    planted = planted_feet(pts, fps, 1.0, ground=0.0)["l"]
    assert planted[:45].all() and planted[160:].all()
    assert not planted[55:75].any()
    assert not planted[105:145].any()


def _phases(planted: dict[str, np.ndarray], keep: np.ndarray) -> list[tuple[str, int]]:
    """Support phases ('L', 'R', 'B' both, 'N' none) with their lengths, on the ``keep`` frames."""
    lft, rgt = planted["l"][keep], planted["r"][keep]
    state = np.where(lft & rgt, "B", np.where(lft, "L", np.where(rgt, "R", "N")))
    out: list[tuple[str, int]] = []
    for s in state:
        if out and out[-1][0] == s:
            out[-1] = (s, out[-1][1] + 1)
        else:
            out.append((str(s), 1))
    return out


@pytest.mark.parametrize("name", WALKS)
def test_walks_alternate_planted_feet(name):
    """Walking: left and right stance phases alternate, with double support between them."""
    c = clip(name)
    sup = c.model.support(c.world, c.fps)
    walk = walking_frames(c)
    keep = np.zeros(len(c.world), bool)
    keep[walk] = True
    phases = _phases(sup.planted, keep)
    # Drop the partial phases at both ends of the stretch.
    phases = phases[1:-1]
    single = [s for s, n in phases if s in "LR"]
    assert len(single) >= 4, f"{name}: {phases}"
    assert all(a != b for a, b in zip(single, single[1:], strict=False)), f"{name}: {phases}"
    assert single.count("L") >= 2 and single.count("R") >= 2
    # Between two single-support phases comes a double-support one (no flight, no direct switch):
    # at least all but one of the transitions.
    idx = [i for i, (s, _) in enumerate(phases) if s in "LR"]
    between = [phases[i + 1][0] for i in idx[:-1]]
    assert between.count("B") >= len(between) - 1, f"{name}: {phases}"
    # Single-support phases last a human time: 0.2 s (a brisk walk) to 2.5 s (the slow sneak).
    for s, n in phases:
        if s in "LR":
            assert 0.2 <= n / c.fps <= 2.5, f"{name}: {s} stance of {n / c.fps:.2f} s"


def test_punching_in_place_keeps_both_feet_planted():
    """The CC_Base punch clip strikes from a planted stance: both feet planted on most frames."""
    c = clip("cmu_02_05_punch_strike_ccbase_60fps")
    sup = c.model.support(c.world, c.fps)
    assert np.mean(sup.planted["l"] & sup.planted["r"]) > 0.9


def test_kick_lifts_the_kicking_foot():
    """The axe kick: one foot leaves the floor for a while (it is the threat), the other stays planted."""
    c = clip("eyesjapan_karate-07-kakato_otoshi-yokoyama")
    sup = c.model.support(c.world, c.fps)
    fp = c.model.foot_points(c.world)
    lift = {s: (fp[s][..., 2].min(axis=1) - sup.ground) * c.model.metres_per_unit for s in "lr"}
    kicker = max(lift, key=lambda s: lift[s].max())
    other = "r" if kicker == "l" else "l"
    assert lift[kicker].max() > 0.8  # an axe kick raises the foot above the hips
    up = lift[kicker] > 0.3
    assert not sup.planted[kicker][up].any()
    assert sup.planted[other][up].mean() > 0.9


# ------------------------------------------------------------------------------------------------
# Foot geometry and support polygon


def test_foot_geometry_is_human(clip_name):
    """Feet built from the rest pose: 20-32 cm heel to toe, 8-11 cm wide at the ball, along the facing."""
    c = clip(clip_name)
    w = c.world[::25]
    fp = c.model.foot_points(w)
    facing, left = c.model.frame(w)
    mpu = c.model.metres_per_unit
    for s in ("l", "r"):
        p = fp[s]
        assert p.shape == (len(w), len(CONTACT_NAMES), 3)
        heel = p[:, :2].mean(axis=1)
        length = np.linalg.norm(p[:, 4] - heel, axis=1) * mpu
        assert np.all((0.20 < length) & (length < 0.32)), (s, length.min(), length.max())
        width = np.linalg.norm(p[:, 3] - p[:, 2], axis=1) * mpu
        np.testing.assert_allclose(width, 0.09, rtol=1e-4)
        along = np.einsum("fi,fi->f", p[:, 4] - heel, facing) * mpu
        assert np.median(along) > 0.15
        # The outer points are on the outside: left of the left foot, right of the right foot.
        out = np.einsum("fi,fi->f", p[:, 3] - p[:, 2], left)
        assert np.median(np.sign(out)) == (1 if s == "l" else -1)


def test_rest_feet_stand_on_the_sole_plane():
    """At rest the five contact points of each foot lie at one height, a human ankle height below it."""
    c = clip("eyesjapan_walk-03-sneak-yokoyama")
    rest = rest_world(c.skel)[None]
    fp = c.model.foot_points(rest)
    ankle = c.model.points(rest)["ankle_l"][0, 2]
    z = fp["l"][0, :, 2]
    np.testing.assert_allclose(z, z[0], atol=1e-9)
    assert 0.05 < (ankle - z[0]) * c.model.metres_per_unit < 0.09


@pytest.mark.parametrize("name", ["cmu_131_01_start_walk_stop_3dsmax", "eyesjapan_walk-03-sneak-yokoyama",
                                  "eyesjapan_fighting-01-provocation-takiguchi"])
def test_standing_com_is_inside_the_support_polygon(name):
    """Standing on both feet (the longest double support of at least 0.25 s): COM inside, margin > 0."""
    c = clip(name)
    sup = c.model.support(c.world, c.fps)
    stand = longest_run(sup.planted["l"] & sup.planted["r"])
    assert (stand.stop - stand.start) / c.fps >= 0.25, f"{name}: no standing phase"
    margins = sup.margin_m[stand]
    assert np.all(margins > 0), f"{name}: frames {stand}: min margin {margins.min():.3f} m"
    # A standing polygon covers both feet: 0.03 - 0.3 m^2.
    mid = (stand.start + stand.stop) // 2
    poly = sup.polygon(mid) * c.model.metres_per_unit
    area = 0.5 * np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    assert 0.03 < area < 0.3


@pytest.mark.parametrize("name", ["eyesjapan_fighting-31-syotei-yokoyama",
                                  "eyesjapan_fighting-01-provocation-takiguchi"])
def test_tpose_first_frame_is_balanced(name):
    c = clip(name)
    sup = c.model.support(c.world, c.fps)
    assert sup.planted["l"][0] and sup.planted["r"][0]
    assert sup.margin_m[0] > 0.02


def test_single_support_polygon_is_one_foot():
    c = clip("cmu_02_01_walk")
    sup = c.model.support(c.world, c.fps)
    one = np.flatnonzero(sup.planted["l"] & ~sup.planted["r"])
    f = int(one[len(one) // 2])
    poly = sup.polygon(f)
    fl = sup.foot_points["l"][f, :, :2]
    assert 3 <= len(poly) <= 5
    assert all(np.min(np.linalg.norm(fl - v, axis=1)) < 1e-9 for v in poly)
    none = ~sup.planted["l"] & ~sup.planted["r"]
    assert np.all(np.isnan(sup.margin_m[none]))
    assert support_polygon(sup.foot_points, {"l": ~sup.planted["l"] & False, "r": sup.planted["r"] & False},
                           f).shape == (0, 2)


@pytest.mark.parametrize("name", sorted(CLIPS))
def test_margins_are_in_metres(name):
    """Margins are reported in metres: in double support they are within the size of a stance."""
    c = clip(name)
    sup = c.model.support(c.world, c.fps)
    both = sup.planted["l"] & sup.planted["r"]
    if both.any():
        assert np.nanmax(np.abs(sup.margin_m[both])) < 0.6


def test_small_hull_matches_scipy_convex_hull():
    """The per-frame hull of a few contact points (monotone chain) is scipy's ConvexHull, CCW."""
    from scipy.spatial import ConvexHull

    from anticipation_addon.core.contact import _hull_ccw

    rng = np.random.default_rng(0)
    for n in (3, 4, 5, 8, 10, 20):
        for _ in range(50):
            p = rng.normal(size=(n, 2))
            ref = p[ConvexHull(p).vertices]
            got = _hull_ccw(p)
            assert len(got) == len(ref)
            k = int(np.argmin(np.linalg.norm(ref - got[0], axis=1)))
            assert np.allclose(np.roll(ref, -k, axis=0), got)


def _per_frame(feet, planted, ground=None, max_height=None):
    return [support_polygon(feet, planted, f, ground, max_height) for f in range(len(feet["l"]))]


def _assert_same_polygons(feet, planted, ground=None, max_height=None):
    polys, counts = support_polygons(feet, planted, ground, max_height)
    ref = _per_frame(feet, planted, ground, max_height)
    assert counts.tolist() == [len(q) for q in ref]
    for f, q in enumerate(ref):
        np.testing.assert_array_equal(polys[f, :len(q)], q)     # vertex for vertex, in the same order
        if len(q):
            pad = np.broadcast_to(q[-1], (polys.shape[1] - len(q), 2))    # padded with its last vertex
            np.testing.assert_array_equal(polys[f, len(q):], pad)


@pytest.mark.parametrize("name", ["cmu_131_01_start_walk_stop_3dsmax", "eyesjapan_walk-03-sneak-yokoyama"])
def test_batched_support_polygons_are_the_per_frame_hulls(name):
    """Every frame's support polygon at once (the synthesis' per-frame balance) is each frame's own hull."""
    c = clip(name)
    sup = c.model.support(c.world, c.fps)
    _assert_same_polygons(sup.foot_points, sup.planted, sup.ground, sup.contact_height)
    _assert_same_polygons(sup.foot_points, sup.planted)
    margins = support_margins(sup.com[:, :2], sup.foot_points, sup.planted, sup.ground, sup.contact_height)
    ref = [support_margin(sup.com[f, :2], q) for f, q in
           enumerate(_per_frame(sup.foot_points, sup.planted, sup.ground, sup.contact_height))]
    np.testing.assert_allclose(margins, ref, rtol=0, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(-3, 3), st.integers(-3, 3), st.integers(0, 2)), min_size=10,
                max_size=10), st.lists(st.booleans(), min_size=2, max_size=2), st.floats(0.1, 3.0))
def test_batched_support_polygons_agree_on_degenerate_feet(pts, planted, scale):
    """Repeated, collinear and lifted points (a coarse grid) give the per-frame hulls too."""
    p = np.array(pts, float) * scale
    feet = {"l": p[None, :5], "r": p[None, 5:]}
    flags = {"l": np.array(planted[:1]), "r": np.array(planted[1:])}
    _assert_same_polygons(feet, flags)
    _assert_same_polygons(feet, flags, 0.0, 1.5 * scale)


def test_batched_support_polygons_of_random_feet():
    """Thousands of frames of random feet, some feet lifted: the same polygons as frame by frame."""
    rng = np.random.default_rng(3)
    feet = {s: rng.normal(size=(400, 5, 3)) for s in "lr"}
    planted = {s: rng.random(400) < 0.7 for s in "lr"}
    _assert_same_polygons(feet, planted)
    _assert_same_polygons(feet, planted, -0.5, 0.8)


@pytest.mark.parametrize("name", sorted(CLIPS))
def test_support_from_the_feet_alone_is_the_whole_clips(name):
    """An analysis measures the support from a ClipWorld, which chains only the feet's bones on every
    frame: the floor, the planted frames, the contact points, the COM and the margins are those of the
    whole clip's world matrices."""
    from anticipation_addon.adapters.action_io import read_pose_channels
    from anticipation_addon.core.fk import ClipWorld

    c = clip(name)
    pose, _ = read_pose_channels(import_clip(name))
    full = c.model.support(c.world, c.fps)
    lazy = c.model.support(ClipWorld(c.skel, pose), c.fps)
    assert lazy.ground == pytest.approx(full.ground, abs=1e-9)
    for s in "lr":
        assert np.array_equal(lazy.planted[s], full.planted[s])
        np.testing.assert_allclose(lazy.foot_points[s], full.foot_points[s], rtol=0, atol=1e-9)
    np.testing.assert_allclose(lazy.com, full.com, rtol=0, atol=1e-9)
    np.testing.assert_allclose(lazy.margin_m, full.margin_m, rtol=0, atol=1e-9)
