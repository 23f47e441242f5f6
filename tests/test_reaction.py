"""The transition into a reaction library after the physics (Section V-C; Zordan et al. 2005, [34]).

``../shared/mocap`` holds no fall clip, so the library is built honestly from the real clip it is used
on: ``cmu_131_01_start_walk_stop_3dsmax`` (stance, crouch, walk, posed stop) is imported once, and two
reaction actions are made by copying its action and keeping a segment of its keys: ``crouch`` (frames
1-200, the stance and crouch) and ``stop`` (frames 800-994, the walk's end and the posed stop), both
marked ``anticipation_reaction = "falls"``.  They are on the same rig, as a library must be.

Asserted, on Blender's own evaluation of the result: a 5 kg medicine ball at 30 m/s with ``auto`` goes
into the library, a volleyball at 26 m/s returns; after the blend the result is the reaction clip moved
by one rigid yaw and horizontal shift (estimated from the result itself), and that shift puts the
clip's root and facing at the matched frame on the simulated body's at the release (1 cm, 2 degrees);
``search`` picks the least-cost frame of a brute-force reference computed here from the library's
evaluated poses; no bone jumps at the release or at the blend's end beyond the motion's own rate; the
source action and the library actions keep every key.  The bad inputs (no library, a library naming no
action, an empty one, one on another rig) are refused with one line, and nothing changes.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import action_keys, import_clip, other_rig_action  # noqa: E402

from anticipation_addon import compat  # noqa: E402
from anticipation_addon.adapters.bake import bake_threat, create_threat  # noqa: E402
from anticipation_addon.adapters.check import read_motion  # noqa: E402
from anticipation_addon.adapters.impact import ImpactError, apply_impact  # noqa: E402
from anticipation_addon.adapters.rig_read import rig_model  # noqa: E402
from anticipation_addon.core import quality  # noqa: E402
from anticipation_addon.core import reaction as core  # noqa: E402
from anticipation_addon.core.frame import character_frame  # noqa: E402

STOP = "cmu_131_01_start_walk_stop_3dsmax"         # 120 fps, 994 frames, CMU units
LIBRARY = "falls"
SEGMENTS = {"crouch": (1, 200), "stop": (800, 994)}
FRAME = 250


def segment(source, arm, name: str, first: int, last: int, library: str = LIBRARY):
    """A copy of ``source`` keeping only its keys on frames ``first``-``last``, marked as a reaction (with
    a fake user, so that it is saved)."""
    act = source.copy()
    act.name = name
    for fc in compat.fcurves_of(act, arm):
        n = len(fc.keyframe_points)
        co = np.empty(2 * n, np.float32)
        fc.keyframe_points.foreach_get("co", co)
        co = co.reshape(-1, 2)
        keep = co[(co[:, 0] >= first) & (co[:, 0] <= last)]
        fc.keyframe_points.clear()
        fc.keyframe_points.add(len(keep))
        fc.keyframe_points.foreach_set("co", keep.ravel())
        fc.update()
    act["anticipation_reaction"] = library
    act.use_fake_user = True             # as a user keeps a library action (no object uses it)
    return act


def _evaluated(arm, scene, action, frames) -> np.ndarray:
    """(F, B, 4, 4) Blender's own world matrices of every pose bone with ``action`` assigned (the
    armature's action and slot are put back afterwards)."""
    ad = arm.animation_data
    was = ad.action, getattr(ad, "action_slot", None)
    compat.assign_action(arm, action)
    try:
        return read_motion(arm, scene, np.asarray(frames, float))[1]
    finally:
        compat.assign_action(arm, *was)


def _threat(arm, scene, name, speed, mass=None, frame=FRAME):
    thr = create_threat(arm, scene, frame=frame, speed=speed, startle=False, name=name)
    if mass is not None:
        thr.anticipation_threat.mass = mass
    return thr


@pytest.fixture(scope="module")
def lib(addon):
    arm = import_clip(STOP)
    scene = bpy.context.scene
    source = arm.animation_data.action
    actions = {n: segment(source, arm, n, *span) for n, span in SEGMENTS.items()}
    keys = {n: action_keys(a, arm) for n, a in actions.items()}
    return arm, scene, source, actions, keys


@pytest.fixture(scope="module")
def hits(lib):
    """A medicine ball (5 kg, 30 m/s) and a volleyball (26 m/s) at the head, both ``auto``."""
    arm, scene, source, actions, keys = lib
    source_keys = action_keys(source, arm)
    out = {}
    for name, speed, mass in (("med", 30.0, 5.0), ("vb", 26.0, None)):
        res = bake_threat(_threat(arm, scene, name, speed, mass), scene)
        rep = apply_impact(res, scene, transition="auto", reaction_library=LIBRARY)
        out[name] = (res, rep)
    out["source_keys"] = source_keys
    return out


def test_auto_sends_the_medicine_ball_into_the_library_and_the_volleyball_back(lib, hits):
    arm, scene, *_ = lib
    res, rep = hits["med"]
    assert rep.transition == "reaction" and rep.reaction["action"] in SEGMENTS, rep
    assert np.linalg.norm(rep.impulse_n_s) > core_threshold() > np.linalg.norm(hits["vb"][1].impulse_n_s)
    marks = {m.name: m.frame for m in scene.timeline_markers}
    assert marks["med:reaction"] == rep.release_frame + rep.reaction["blend_frames"] + 1
    assert rep.return_frame is None
    vb_res, vb = hits["vb"]
    assert vb.transition == "return" and vb.reaction is None and vb.return_frame is not None
    assert "vb:reaction" not in marks and marks["vb:return"] == vb.return_frame


def core_threshold() -> float:
    from anticipation_addon.adapters.reaction import DEFAULT_IMPULSE_THRESHOLD_N_S

    return DEFAULT_IMPULSE_THRESHOLD_N_S


def _yaw_of(m: np.ndarray) -> float:
    """The yaw (degrees) of a rotation that turns only about the vertical."""
    return math.degrees(math.atan2(m[1, 0], m[0, 0]))


def _facing(model, world: np.ndarray) -> np.ndarray:
    """(F, 3) the product's facing (the character frame of Section III-B), each frame on its own."""
    pts = model.points(world)
    return np.stack([character_frame({k: v[i] for k, v in pts.items()})[0] for i in range(len(world))])


def test_after_the_blend_the_result_is_the_reaction_moved_rigidly_onto_the_release(lib, hits):
    arm, scene, _source, actions, _keys = lib
    res, rep = hits["med"]
    sim = rep.simulation
    model = rig_model(arm)
    pelvis = [b.name for b in arm.pose.bones].index(model.role_map["pelvis"][0])
    clip = actions[rep.reaction["action"]]
    m = int(rep.reaction["frame"])
    on = rep.release_frame + rep.reaction["blend_frames"] + 1        # the first frame on the reaction
    last = int(res.source.frame_range[1])
    lib_last = int(clip.frame_range[1])
    frames = np.arange(on, min(last, on + 60) + 1)
    got = _evaluated(arm, scene, res.action, frames)
    want = _evaluated(arm, scene, clip, np.minimum(m + frames - rep.release_frame, lib_last))
    # One rigid transform (yaw + horizontal move) estimated on the first reaction frame from the pelvis.
    t = got[0, pelvis] @ np.linalg.inv(want[0, pelvis])
    assert abs(t[2, 3]) * sim.metres_per_unit < 1e-3 and np.abs(t[:3, 2] - [0, 0, 1]).max() < 1e-4
    moved = t[None, None] @ want
    err = np.linalg.norm(moved[..., :3, 3] - got[..., :3, 3], axis=-1) * sim.metres_per_unit
    assert err.max() < 1e-3, err.max()          # every bone on every frame: the reaction's pose, 1 mm
    # The same transform puts the clip's root and facing at the matched frame on the release's.
    at_m = t @ _evaluated(arm, scene, clip, [m])[0]
    release = sim.bone_world[-1]
    gap = np.linalg.norm(at_m[pelvis, :2, 3] - release[pelvis, :2, 3]) * sim.metres_per_unit
    f_clip, f_sim = _facing(model, at_m[None])[0], _facing(model, release[None])[0]
    turn = math.degrees(math.acos(np.clip(f_clip @ f_sim, -1.0, 1.0)))
    assert gap < 0.01 and turn < 2.0, (gap, turn)


def _features_by_hand(model, world: np.ndarray, fps: float) -> np.ndarray:
    """The documented features, frame by frame with scipy (a reference for :func:`core.features`)."""
    from scipy.spatial.transform import Rotation as R

    skel = model.skeleton
    root = skel.index(model.role_map["pelvis"][0])
    bones = sorted({skel.index(b) for names in model.role_map.values() for b in names} - {root})
    mpu = model.metres_per_unit
    facing = _facing(model, world)
    rows = []
    for i in range(1, len(world)):
        def rot(f, b):
            m = world[f, b, :3, :3]
            return m / np.linalg.norm(m, axis=0)

        def head(f):
            x = facing[f] / np.linalg.norm(facing[f])
            return np.stack([x, np.cross([0, 0, 1.0], x), [0, 0, 1.0]], axis=1)

        def local(f, b):
            p = skel.parents[b]
            return (rot(f, p).T if p >= 0 else head(f).T) @ rot(f, b)

        pose = [(head(i).T @ rot(i, root)).ravel()] + [local(i, b).ravel() for b in bones]
        vel = [R.from_matrix(rot(i - 1, root).T @ rot(i, root)).as_rotvec() * fps]
        vel += [R.from_matrix(local(i - 1, b).T @ local(i, b)).as_rotvec() * fps for b in bones]
        lin = head(i).T @ (world[i, root, :3, 3] - world[i - 1, root, :3, 3]) * mpu * fps
        rows.append(np.concatenate([math.sqrt(core.POSE_WEIGHT) * np.concatenate(pose),
                                    [math.sqrt(core.HEIGHT_WEIGHT) * world[i, root, 2, 3] * mpu],
                                    math.sqrt(core.ANGULAR_VELOCITY_WEIGHT) * np.concatenate(vel),
                                    math.sqrt(core.LINEAR_VELOCITY_WEIGHT) * lin]))
    return np.array(rows)


def test_search_picks_the_frame_of_least_cost(lib):
    """A volleyball with ``search``: the library is always used, and the frame chosen is the least-cost
    one of a brute-force comparison computed here from Blender's evaluation of every library frame."""
    arm, scene, _source, actions, _keys = lib
    res = bake_threat(_threat(arm, scene, "probe", 26.0, frame=150), scene)
    rep = apply_impact(res, scene, transition="search", reaction_library=LIBRARY)
    assert rep.transition == "reaction"
    model = rig_model(arm)
    fps = rep.simulation.fps
    query = _features_by_hand(model, rep.simulation.bone_world[-2:], fps)[0]
    best = (None, None, math.inf)
    second = math.inf
    for name, act in sorted(actions.items()):
        first, last = (int(round(v)) for v in act.frame_range)
        frames = np.arange(first, last + 1)
        feats = _features_by_hand(model, _evaluated(arm, scene, act, frames), fps)
        cost = ((feats - query) ** 2).sum(axis=1)
        order = np.argsort(cost)
        if cost[order[0]] < best[2]:
            second = min(best[2], cost[order[1]])
            best = (name, int(frames[1:][order[0]]), float(cost[order[0]]))
        else:
            second = min(second, cost[order[0]])
    assert second > best[2] * (1 + 1e-6)            # a unique minimum: the comparison can fail
    assert (rep.reaction["action"], int(rep.reaction["frame"])) == best[:2], (rep.reaction, best)
    assert rep.reaction["cost"] == pytest.approx(best[2], rel=1e-3)


def test_no_bone_jumps_at_the_release_or_at_the_end_of_the_blend(lib, hits):
    """Each bone's angle per frame (Blender's evaluation) around the release and the blend's end, against
    the motion's own rate there: the simulation's over its last frames, the reaction clip's after it (and
    the bones the simulation holds still, against issue 11's 1,000 deg/s)."""
    arm, scene, _source, actions, _keys = lib
    res, rep = hits["med"]
    names = [b.name for b in arm.pose.bones]
    parents = [names.index(b.parent.name) if b.parent else -1 for b in arm.pose.bones]
    r, on = rep.release_frame, rep.release_frame + rep.reaction["blend_frames"] + 1

    def steps(action, frames):
        rot = quality.local_rotations(_evaluated(arm, scene, action, frames), parents)
        return quality.angle_between(rot[1:], rot[:-1])        # (F-1, B) degrees per frame

    around = steps(res.action, np.arange(r - 2, r + 4))            # steps into r-1 .. r+3
    own = steps(res.action, np.arange(rep.switch_frame, r + 1)).max(axis=0)   # the simulation's rate
    # Bones the ragdoll carries rigidly (fingers, twist bones: still over the simulation) set off from
    # rest into the blend: no faster than issue 11's budget floor, 1,000 deg/s.
    still = own < 1e-6
    fps = scene.render.fps / scene.render.fps_base
    assert (around[:, still] * fps).max(initial=0.0) < 1000.0
    jump = (around[:, ~still] - own[None, ~still]).max()
    clip = actions[rep.reaction["action"]]
    m = int(rep.reaction["frame"])
    k = on - r
    after = steps(res.action, np.arange(on - 3, on + 4))
    clip_own = steps(clip, np.arange(m + k - 3, m + k + 4)).max(axis=0)
    jump_end = (after - np.maximum(clip_own, own)[None]).max()
    assert jump < 3.0 and jump_end < 3.0, (jump, jump_end)


def test_the_source_and_the_library_keep_every_key(lib, hits):
    arm, _scene, source, actions, keys = lib
    now = action_keys(source, arm)
    before = hits["source_keys"]
    assert now.keys() == before.keys() and all(np.array_equal(now[k], v) for k, v in before.items())
    for name, act in actions.items():
        cur = action_keys(act, arm)
        assert cur.keys() == keys[name].keys()
        assert all(np.array_equal(cur[k], v) for k, v in keys[name].items()), name


@pytest.mark.parametrize("case", ["search without a library", "a library naming no action",
                                  "an empty library", "a library on another rig"])
def test_a_library_that_cannot_be_used_is_refused_and_nothing_changes(lib, case):
    arm, scene, *_ = lib
    res = bake_threat(_threat(arm, scene, "bad", 26.0, frame=150), scene)
    name, made = LIBRARY + "_bad", []
    if case == "search without a library":
        name, words = "", "needs a reaction library"
    elif case == "a library naming no action":
        words = "no action is in the reaction library"
    elif case == "an empty library":
        empty = bpy.data.actions.new("empty_fall")
        empty["anticipation_reaction"] = name
        made.append(empty)
        words = "is empty"
    else:
        other = other_rig_action("other_fall")
        other["anticipation_reaction"] = name
        made.append(other)
        words = "is for another rig"
    before = action_keys(res.action, arm), sorted((m.name, m.frame) for m in scene.timeline_markers)
    with pytest.raises(ImpactError, match=words) as info:
        apply_impact(res, scene, transition="search", reaction_library=name)
    assert len(str(info.value).splitlines()) == 1
    after = action_keys(res.action, arm), sorted((m.name, m.frame) for m in scene.timeline_markers)
    assert after[1] == before[1] and after[0].keys() == before[0].keys()
    assert all(np.array_equal(after[0][k], v) for k, v in before[0].items())
    for act in made:
        del act["anticipation_reaction"]
