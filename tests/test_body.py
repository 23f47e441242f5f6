"""Body model on the real clips: scale from the rig, de Leva segment masses, whole-body COM, facing.

Sections III-B (character model, Z up and X facing) and IV (centre of mass); de Leva (1996) Table 4.
The clips are read with Blender's BVH importer, mapped by :func:`auto_map`, evaluated by :mod:`fk`
(which the FK tests hold to Blender's own pose bones), and one test here reads Blender's evaluated
pose bones directly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import CLIPS, import_clip

from anticipation_addon.core import body, fk
from anticipation_addon.core.frame import character_frame
from anticipation_addon.core.mapping import auto_map
from anticipation_addon.core.rig import RigModel, metres_per_unit, rest_height, rest_world, standing_score
from anticipation_addon.core.roles import RoleMap
from anticipation_addon.core.skeleton import Skeleton

WALKS = [n for n, c in CLIPS.items() if c.get("walk")]
#: Clips whose first frame is a T-pose (../shared/mocap/README.md).
TPOSE_FIRST = ["eyesjapan_fighting-31-syotei-yokoyama", "eyesjapan_fighting-01-provocation-takiguchi"]


@dataclass
class Clip:
    name: str
    skel: Skeleton
    role_map: RoleMap
    world: np.ndarray  # (F, B, 4, 4)
    fps: float
    model: RigModel

    @property
    def known_mpu(self) -> float:
        return CLIPS[self.name]["m_per_unit"]


_CACHE: dict[str, Clip] = {}


def scene_world(obj) -> tuple[Skeleton, np.ndarray, float]:
    """Skeleton, world matrices of every frame of the action (its first frame first) and fps of ``obj``."""
    import bpy

    from anticipation_addon.adapters.action_io import read_pose_channels
    from anticipation_addon.adapters.armature import skeleton_from_armature

    bpy.context.view_layer.update()
    skel = skeleton_from_armature(obj)
    pose, _missing = read_pose_channels(obj)
    scene = bpy.context.scene
    return skel, fk.world_matrices(skel, pose), scene.render.fps / scene.render.fps_base


def blender_world(obj, frames) -> np.ndarray:
    """(F, B, 4, 4) Blender's own evaluated pose bones in world space (``frame_set``)."""
    import bpy

    names = [b.name for b in obj.data.bones]
    out = np.zeros((len(frames), len(names), 4, 4))
    for k, f in enumerate(frames):
        bpy.context.scene.frame_set(int(f))
        mw = np.array(obj.matrix_world)
        for i, n in enumerate(names):
            out[k, i] = mw @ np.array(obj.pose.bones[n].matrix)
    return out


def clip(name: str) -> Clip:
    """The clip imported, mapped and evaluated on every frame (cached: importing is the slow part)."""
    if name not in _CACHE:
        obj = import_clip(name)
        skel, world, fps = scene_world(obj)
        role_map = auto_map(skel)
        model = RigModel.build(skel, role_map, reference=world[::10])
        _CACHE[name] = Clip(name, skel, role_map, world, fps, model)
    return _CACHE[name]


# ------------------------------------------------------------------------------------------------
# de Leva (1996) table


@pytest.mark.parametrize("sex", ["male", "female"])
@pytest.mark.parametrize("mass", [45.0, 70.0, 112.5])
def test_segment_masses_sum_to_total_mass(sex, mass):
    m = body.segment_masses(mass, sex)
    assert len(m) == 16  # head, 3 trunk parts, 6 limb segments per side
    assert sum(m.values()) == pytest.approx(mass, rel=1e-9)
    assert m["thigh_l"] == m["thigh_r"]
    # The trunk (43.46 % male, 42.57 % female in de Leva's Table 4) is the heaviest part.
    trunk = sum(m[p] for p in body.TRUNK_PARTS) / mass
    assert trunk == pytest.approx(0.4346 if sex == "male" else 0.4257, abs=1e-4)


def test_bad_body_parameters_are_refused():
    with pytest.raises(ValueError, match="positive"):
        body.segment_masses(0.0)
    with pytest.raises(ValueError, match="sex"):
        body.segment_masses(70.0, "robot")


def test_trunk_is_cut_by_arc_length():
    """A straight vertical spine 60.33 long is cut at de Leva's 24.21 / 21.55 / 14.57 lengths."""
    pts = {"neck": np.array([[0.0, 0.0, 60.33]]), "back": np.array([[0.0, 0.0, 40.0]]),
           "pelvis": np.array([[0.0, 0.0, 0.0]]),
           "hip_l": np.array([[10.0, 0.0, 0.0]]), "hip_r": np.array([[-10.0, 0.0, 0.0]])}
    cuts = body.trunk_cuts(pts)[0]
    np.testing.assert_allclose(cuts[:, 2], [60.33, 60.33 - 24.21, 14.57, 0.0], atol=1e-9)
    # A bent spine (neck 30 units forward of the back) is measured along the bend, not vertically.
    pts["neck"] = np.array([[0.0, 30.0, 40.0]])
    cuts = body.trunk_cuts(pts)[0]
    total = 30.0 + 40.0
    assert np.linalg.norm(cuts[1] - pts["neck"][0]) == pytest.approx(total * 24.21 / 60.33)


# ------------------------------------------------------------------------------------------------
# Scale from the rig


def test_rest_height_is_a_human_height(clip_name):
    """With the file's known scale, the rig's measured standing height is a human one (1.40 - 2.0 m).

    The measured heights are 1.45 m (CMU subject 131, whose head end site is low), 1.59 (CMU 02), 1.63
    (Eyes, JAPAN takiguchi), 1.71 (Eyes, JAPAN yokoyama) and 1.89 m (the Reallusion dummy).
    """
    c = clip(clip_name)
    h_m = rest_height(c.skel, c.role_map) * c.known_mpu
    assert 1.40 <= h_m <= 2.0, f"{clip_name}: {h_m:.3f} m"
    # The derived scale for the default 1.75 m is then right to within the spread of human heights.
    ratio = metres_per_unit(c.skel, c.role_map) / c.known_mpu
    assert 0.8 < ratio < 1.25, f"{clip_name}: derived/known metres per unit = {ratio:.3f}"


def test_rest_height_matches_the_standing_height_in_the_clip(clip_name):
    """The rest-pose measure agrees within 5 % with how tall the character stands in its own motion.

    Standing height in the clip: the head top above the estimated floor, 95th percentile over the
    frames where both feet are planted.  Nothing of the rest pose is used for it but the bones.
    """
    c = clip(clip_name)
    sup = c.model.support(c.world, c.fps)
    both = sup.planted["l"] & sup.planted["r"]
    assert both.sum() > 0.1 * c.fps, f"{clip_name}: no double support to measure on"
    top = c.model.points(c.world)["head_top"][both, 2] - sup.ground
    standing = float(np.percentile(top, 95))
    assert c.model.height_units == pytest.approx(standing, rel=0.05), (
        f"{clip_name}: rest {c.model.height_units * c.known_mpu:.3f} m, "
        f"standing {standing * c.known_mpu:.3f} m")


def test_rigify_metarig_in_metres():
    """Blender's bundled Rigify human meta-rig is authored in metres, floor at Z = 0.

    Its measured height is its bones' span (1.98 m) within 2 cm, its heels sit where its heel bones
    are, and its COM is at a human 0.55 - 0.58 of the height.
    """
    import io
    from contextlib import redirect_stdout

    import bpy
    from conftest import reset_blender

    from anticipation_addon.adapters.armature import skeleton_from_armature

    reset_blender()
    with redirect_stdout(io.StringIO()):
        bpy.ops.preferences.addon_enable(module="rigify")
        bpy.ops.object.armature_human_metarig_add()
    skel = skeleton_from_armature(bpy.context.object)
    model = RigModel.build(skel, auto_map(skel))
    z = np.concatenate([skel.heads[:, 2], skel.tails[:, 2]])
    span = z.max() - z.min()
    assert model.height_units == pytest.approx(span, abs=0.02)
    rest = rest_world(skel)[None]
    heel_bone = skel.index("heel.02.L")  # Rigify's heel bone runs across the back of the heel
    heel = model.points(rest)["heel_l"][0]
    assert np.linalg.norm(heel[:2] - 0.5 * (skel.heads[heel_bone, :2] + skel.tails[heel_bone, :2])) < 0.02
    assert abs(heel[2]) < 0.02  # the sole is on the floor
    com = model.com(rest)[0, 2] / model.height_units
    assert 0.55 <= com <= 0.58


def test_character_height_sets_the_scale():
    c = clip("cmu_02_01_walk")
    tall = RigModel.build(c.skel, c.role_map, character_height=1.90)
    assert tall.height_m == pytest.approx(1.90)
    assert tall.metres_per_unit / c.model.metres_per_unit == pytest.approx(1.90 / 1.75)
    with pytest.raises(ValueError, match="positive"):
        RigModel.build(c.skel, c.role_map, character_height=0.0)


def test_missing_roles_are_named():
    c = clip("cmu_02_01_walk")
    rm = {r: b for r, b in c.role_map.items() if r not in ("knee_l", "head")}
    with pytest.raises(ValueError, match="head.*knee_l"):
        RigModel.build(c.skel, rm)


def test_rest_pose_that_is_not_standing_needs_reference_frames():
    """The Reallusion CC_Base rest points every bone up (legs too): the feet come from a standing frame."""
    c = clip("cmu_02_05_punch_strike_ccbase_60fps")
    assert standing_score(rest_world(c.skel), c.skel, c.role_map) < 0
    with pytest.raises(ValueError, match="not a standing pose"):
        RigModel.build(c.skel, c.role_map)
    # Built from the action's frames, the feet lie flat under the ankles, in the facing direction.
    fp = c.model.foot_points(c.world)
    facing, _ = c.model.frame(c.world)
    for s in ("l", "r"):
        heel = fp[s][:, :2].mean(axis=1)
        ball = fp[s][:, 2:4].mean(axis=1)
        along = np.einsum("fi,fi->f", ball - heel, facing)
        assert np.median(along) * c.known_mpu == pytest.approx(0.16, abs=0.05)


# ------------------------------------------------------------------------------------------------
# Centre of mass


def _rest_ratios(c: Clip) -> tuple[float, float, float]:
    rest = rest_world(c.skel)[None]
    return _pose_ratios(c, rest)


def _pose_ratios(c: Clip, world: np.ndarray) -> tuple[float, float, float]:
    """COM, mid-hip and navel (omphalion) heights over the sole, as fractions of head-top height."""
    pts = c.model.points(world)
    fp = c.model.foot_points(world)
    sole = min(fp["l"][0, :, 2].min(), fp["r"][0, :, 2].min())
    height = pts["head_top"][0, 2] - sole
    com = c.model.com(world)[0, 2]
    cuts = body.trunk_cuts(pts)[0]
    return (com - sole) / height, (cuts[3, 2] - sole) / height, (cuts[2, 2] - sole) / height


@pytest.mark.parametrize("name", [n for n in sorted(CLIPS) if "ccbase" not in n])
def test_rest_com_lies_between_hips_and_navel(name):
    """T-pose COM: 0.53 - 0.65 of the height, at the hip joints' level or above, below the navel.

    Mocap skeletons put the hip joints anywhere from 0.55 (CMU 02) to 0.62 (Eyes, JAPAN takiguchi) of
    the height, so the COM is checked against the rig's own hips and navel (omphalion, de Leva's cut).
    """
    c = clip(name)
    com, hips, navel = _rest_ratios(c)
    assert 0.53 <= com <= 0.65, f"{name}: COM at {com:.3f} of the height"
    assert hips - 0.02 <= com < navel, f"{name}: COM {com:.3f}, hips {hips:.3f}, navel {navel:.3f}"


@pytest.mark.parametrize("name", TPOSE_FIRST)
def test_first_frame_tpose_com(name):
    c = clip(name)
    com, hips, navel = _pose_ratios(c, c.world[:1])
    assert 0.53 <= com <= 0.65 and hips - 0.02 <= com < navel, (com, hips, navel)


def test_com_is_mass_weighted_mean_of_segments():
    c = clip("eyesjapan_walk-03-sneak-yokoyama")
    w = c.world[::50]
    pts = c.model.points(w)
    coms = body.segment_coms(pts)
    masses = body.segment_masses(70.0)
    expect = sum(masses[n] * coms[n] for n in masses) / 70.0
    np.testing.assert_allclose(body.whole_body_com(pts, 70.0), expect)
    # Total mass does not move the COM; the female table moves it by less than 2 cm.
    np.testing.assert_allclose(body.whole_body_com(pts, 95.0), expect)
    female = body.whole_body_com(pts, 70.0, "female")
    assert np.abs(female - expect).max() * c.model.metres_per_unit < 0.02
    # Every segment's COM lies between its end points' extremes (they are on the segment chords).
    assert np.all(coms["thigh_l"][:, 2] <= np.maximum(pts["hip_l"][:, 2], pts["knee_l"][:, 2]) + 1e-9)


def test_com_height_over_a_walk():
    """Walking, the COM stays about 0.55 of the height above the floor and bobs by a few centimetres."""
    c = clip("cmu_02_01_walk")
    sup = c.model.support(c.world, c.fps)
    z = (sup.com[:, 2] - sup.ground) * c.model.metres_per_unit
    assert 0.52 * 1.75 < np.median(z) < 0.62 * 1.75
    bob = np.percentile(z, 95) - np.percentile(z, 5)
    assert 0.01 < bob < 0.08, f"vertical COM excursion {bob:.3f} m"


# ------------------------------------------------------------------------------------------------
# Character frame (Section III-B)


def test_rest_rig_faces_minus_y_and_turns_with_its_object():
    import bpy

    obj = import_clip("cmu_02_01_walk")
    skel, _, _ = scene_world(obj)
    model = RigModel.build(skel, auto_map(skel))
    facing, left = character_frame(model.points(rest_world(skel)))
    np.testing.assert_allclose(facing[0], [0.0, -1.0, 0.0], atol=0.05)
    np.testing.assert_allclose(left[0], [1.0, 0.0, 0.0], atol=0.05)
    # Turn the armature object by 90 degrees about Z (and move it): the facing turns with it, to +X.
    obj.rotation_euler = (0.0, 0.0, math.radians(90.0))
    obj.location = (5.0, -3.0, 2.0)
    bpy.context.view_layer.update()
    skel2, _, _ = scene_world(obj)
    model2 = RigModel.build(skel2, auto_map(skel2))
    facing2, left2 = character_frame(model2.points(rest_world(skel2)))
    np.testing.assert_allclose(facing2[0], [1.0, 0.0, 0.0], atol=0.05)
    np.testing.assert_allclose(left2[0], [0.0, 1.0, 0.0], atol=0.05)


def longest_run(mask: np.ndarray) -> slice:
    """The longest run of True in ``mask`` (an empty slice if there is none)."""
    best, start, out = 0, None, slice(0, 0)
    for i, m in enumerate(np.append(mask, False)):
        if m and start is None:
            start = i
        elif not m and start is not None:
            if i - start > best:
                best, out = i - start, slice(start, i)
            start = None
    return out


def travel(c: Clip) -> tuple[np.ndarray, np.ndarray]:
    """Pelvis ground velocity (F, 2) in units/s over 1 s windows (shorter at the ends), speed in m/s."""
    pelvis = c.model.points(c.world)["pelvis"][:, :2]
    k, n = int(round(c.fps / 2)), len(pelvis)
    i = np.arange(n)
    hi, lo = np.minimum(i + k, n - 1), np.maximum(i - k, 0)
    v = (pelvis[hi] - pelvis[lo]) * c.fps / (hi - lo)[:, None]
    return v, np.linalg.norm(v, axis=1) * c.model.metres_per_unit


def walking_frames(c: Clip) -> slice:
    """The walk part of a clip: the longest stretch where the pelvis travels faster than 40 % of the
    clip's brisk (90th percentile) speed, over 1 s windows.  (The sneak walks at a quarter of the CMU
    walks' speed.)"""
    speed = travel(c)[1]
    return longest_run(speed > 0.4 * np.percentile(speed, 90))


@pytest.mark.parametrize("name", WALKS)
def test_walkers_face_where_they_walk(name):
    """While walking, the facing and the direction of travel agree (Section III-B: X facing).

    The CMU 02 walk is straight ahead all the way; the two others also step back and sideways for a
    while (the 3dsMax CMU clip backs off before it walks, the Eyes, JAPAN sneak sidesteps).
    """
    c = clip(name)
    facing, left = c.model.frame(c.world)
    v, _ = travel(c)
    walk = walking_frames(c)
    assert (walk.stop - walk.start) > 2 * c.fps, f"{name}: less than two seconds of walking"
    direction = v[walk] / np.linalg.norm(v[walk], axis=1, keepdims=True)
    cos = np.einsum("fi,fi->f", facing[walk, :2], direction)
    assert np.median(cos) > 0.9, np.percentile(cos, [5, 50])
    if name == "cmu_02_01_walk":
        assert np.percentile(cos, 5) > 0.95
    # Unit, horizontal, right-handed with Z up.
    np.testing.assert_allclose(np.linalg.norm(facing, axis=1), 1.0)
    np.testing.assert_allclose(facing[:, 2], 0.0)
    np.testing.assert_allclose(np.cross(facing, left), np.tile([0.0, 0.0, 1.0], (len(facing), 1)), atol=1e-12)


def test_facing_survives_a_degenerate_cue():
    """Shoulders collapsed onto one point: hips and feet still give the facing."""
    c = clip("cmu_02_01_walk")
    pts = c.model.points(c.world[100:110])
    good, _ = character_frame(pts)
    pts["shoulder_r"] = pts["shoulder_l"].copy()
    bad, _ = character_frame(pts)
    assert np.min(np.einsum("fi,fi->f", good, bad)) > 0.98


# ------------------------------------------------------------------------------------------------
# Object transform: non-uniform scale, rotation, translation


@pytest.mark.parametrize(("scale", "com_tol_m", "agree"), [
    ((2.54, 2.54, 2.54), 0.001, 0.995),   # uniform: inches to centimetres, exactly the same body
    ((1.3, 1.3, 1.6), 0.03, 0.95),        # non-uniform: proportions change by 23 %
])
def test_transformed_armature_gives_the_same_body_in_metres(scale, com_tol_m, agree):
    """Scale the armature object, turn it by 135 degrees and move it away from the origin.

    The height in metres is the character height, the COM height above the floor (metres) and the
    planted feet are those of the untouched rig, and the points agree with Blender's evaluated bones.
    A non-uniform scale cannot be undone by one metres-per-unit factor: the straightened legs of the
    CMU A-pose (20 degrees apart) measure 1.4 % short of the Z scale, hence the looser tolerances.
    """
    import bpy

    c = clip("cmu_131_01_start_walk_stop_3dsmax")
    base = c.model.support(c.world, c.fps)
    base_com_m = (base.com[:, 2] - base.ground) * c.model.metres_per_unit

    obj = import_clip(c.name)
    obj.scale = scale
    obj.rotation_euler = (0.0, 0.0, math.radians(135.0))
    obj.location = (40.0, -25.0, 7.5)
    bpy.context.view_layer.update()
    skel, world, fps = scene_world(obj)
    model = RigModel.build(skel, auto_map(skel), character_height=1.75)
    assert rest_height(skel, model.role_map) == pytest.approx(scale[2] * c.model.height_units, rel=0.02)
    assert model.height_m == pytest.approx(1.75)
    sup = model.support(world, fps)
    assert sup.ground == pytest.approx(7.5 + scale[2] * base.ground, abs=0.01 / model.metres_per_unit)
    com_m = (sup.com[:, 2] - sup.ground) * model.metres_per_unit
    assert np.abs(com_m - base_com_m).max() < com_tol_m
    for s in ("l", "r"):
        same = np.mean(sup.planted[s] == base.planted[s])
        assert same >= agree, f"foot {s}: planted state agrees on {same:.1%} of frames"
    # The points come from world matrices that match Blender's own evaluation of the moved object.
    first = int(obj.animation_data.action.frame_range[0])
    idx = [0, 400, 700]
    mine = model.points(world[idx])
    theirs = model.points(blender_world(obj, [first + i for i in idx]))
    for name in ("head_top", "toe_tip_l", "heel_r", "hand_l", "pelvis"):
        np.testing.assert_allclose(mine[name], theirs[name], atol=1e-4 * model.height_units)
