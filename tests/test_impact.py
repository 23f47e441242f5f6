"""The impact in the bake (Section V-C): a bake's threat simulated, keyed, blended back and deflected.

Frontal head threats on real clips are baked (:func:`bake_threat`) and their impact made physical
(:func:`apply_impact`): with the anticipation the ball first touches a hand or forearm, without it the
head; the ball is deflected and its flight keyed on the threat; the keys Blender evaluates are the
simulation's within 1 mm; the result is back on the capture at ``<threat>:return`` with the return's bone
speeds within the check instrument's bound; two runs key the same; the user's action and rigid-body world
are untouched; a miss changes nothing; the command line's flags.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from cli_blends import CMU, run  # noqa: E402
from conftest import action_keys, import_clip  # noqa: E402
from test_ragdoll import _data_names, _rna_hash  # noqa: E402

from anticipation_addon.adapters.bake import bake_threat, create_threat  # noqa: E402
from anticipation_addon.adapters.check import read_motion  # noqa: E402
from anticipation_addon.adapters.impact import ImpactError, apply_impact  # noqa: E402
from anticipation_addon.core import quality  # noqa: E402

WALK = "cmu_02_01_walk"                            # 120 fps, CMU units
FIGHT = "eyesjapan_fighting-31-syotei-yokoyama"    # 30 fps, centimetres
SNEAK = "eyesjapan_walk-03-sneak-yokoyama"         # 30 fps
STOP = "cmu_131_01_start_walk_stop_3dsmax"         # 120 fps
#: Frontal head volleyballs at 26 m/s: clip -> impact frames.
CASES = {WALK: (95, 150, 200, 260), FIGHT: (60, 90, 120), SNEAK: (60, 100, 140), STOP: (150, 250)}
ARMS = {"elbow_l", "elbow_r", "wrist_l", "wrist_r"}     # the forearm and hand bodies


def _angle(a, b) -> float:
    return math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0)))


def _bake(clip: str, frame: int):
    arm = import_clip(clip)
    scene = bpy.context.scene
    thr = create_threat(arm, scene, frame=frame, speed=26.0, startle=False, name="ball")
    return arm, scene, thr, bake_threat(thr, scene)


def _evaluated(arm, scene, action, frames) -> np.ndarray:
    """(F, B, 4, 4) Blender's own world matrices of every pose bone with ``action`` assigned."""
    from anticipation_addon import compat

    compat.assign_action(arm, action)
    return read_motion(arm, scene, np.asarray(frames, float))[1]


def _return_speeds(arm, scene, res, rep) -> tuple[float, float]:
    """(the result's fastest bone, the check instrument's bound) over the return, from the release to
    ``<threat>:return``: each bone's angular speed on Blender's evaluation, the bound from the capture's
    fastest bone over the same frames."""
    frames = np.arange(rep.release_frame, rep.return_frame + 1)
    names = [b.name for b in arm.pose.bones]
    parents = [names.index(b.parent.name) if b.parent else -1 for b in arm.pose.bones]
    fps = scene.render.fps / scene.render.fps_base
    peak = {}
    for key, action in (("result", res.action), ("capture", res.source)):
        rot = quality.local_rotations(_evaluated(arm, scene, action, frames), parents)
        peak[key] = float(np.linalg.norm(quality.angular_velocity(rot, fps), axis=-1).max())
    return peak["result"], max(quality.BONE_SPEED_FACTOR * peak["capture"], quality.BONE_SPEED_MIN_DEG_S)


@pytest.fixture(scope="module")
def survey(addon) -> list[tuple]:
    """Every case baked and simulated with and without the anticipation: (clip, frame, first part
    touched with, without, the ball's deflection with, the return's fastest bone and its bound)."""
    out = []
    for clip, frames in CASES.items():
        arm = import_clip(clip)
        scene = bpy.context.scene
        for f in frames:
            thr = create_threat(arm, scene, frame=f, speed=26.0, startle=False, name=f"ball{f}")
            res = bake_threat(thr, scene)
            with_ = apply_impact(res, scene)
            speeds = _return_speeds(arm, scene, res, with_) if with_.contact_frame else (0.0, 1.0)
            without = apply_impact(bake_threat(thr, scene), scene, anticipation=False)
            out.append((clip, f, with_.first_touched, without.first_touched, with_.deflection_deg, *speeds))
    return out


def test_with_the_anticipation_the_arms_take_the_ball_without_it_the_head(survey):
    n = len(survey)
    arms = sum(s[2] in ARMS for s in survey)
    head = sum(s[2] == "head" for s in survey)
    bare_head = sum(s[3] in {"head", "neck"} for s in survey)
    # On 5.0: 11 of 12 on an arm (one ball touches nothing), none on the head; without the
    # anticipation all 12 on the head.
    assert arms >= 0.9 * n and head <= 0.1 * n, survey
    assert bare_head > n / 2, survey
    # The ball is deflected by the arm it meets (33-149 degrees on 5.0).
    assert all(s[4] > 20.0 for s in survey if s[2] is not None), survey


def test_every_return_stays_within_the_bone_speed_bound(survey):
    assert all(s[5] <= s[6] for s in survey), [(s[0], s[1], round(s[5]), round(s[6])) for s in survey]


@pytest.fixture(scope="module")
def walk(addon):
    arm, scene, thr, res = _bake(WALK, 95)
    source_keys = action_keys(res.source, arm)
    baked = action_keys(res.action, arm)
    path_before = action_keys(res.path_action, res.flight)
    rep = apply_impact(res, scene)
    return arm, scene, thr, res, rep, source_keys, baked, path_before


def test_the_keys_are_the_simulation_within_a_millimetre(walk):
    arm, scene, _thr, res, rep, *_ = walk
    sim = rep.simulation
    assert rep.first_touched in ARMS and rep.contact_frame == sim.contact_frame
    mats = _evaluated(arm, scene, res.action, sim.frames)
    err = np.linalg.norm(mats[..., :3, 3] - sim.bone_world[..., :3, 3], axis=-1) * sim.metres_per_unit
    assert err.max() < 0.001, err.max()


def test_the_result_is_back_on_the_capture_at_the_return_within_the_speed_bound(walk):
    arm, scene, thr, res, rep, *_ = walk
    marks = {m.name: m.frame for m in scene.timeline_markers}
    ret = marks["ball:return"]
    assert ret == rep.return_frame and marks["ball:contact"] == rep.contact_frame
    assert marks["ball:release"] == rep.release_frame
    last = int(res.source.frame_range[1])
    after = np.arange(ret, min(ret + 10, last) + 1)
    got, cap = _evaluated(arm, scene, res.action, after), _evaluated(arm, scene, res.source, after)
    assert np.abs(got - cap).max() < 1e-4
    # The return, from the release to the marker: each bone's angular speed (the check instrument's
    # measure, on Blender's evaluation) within its bound, against the capture's fastest bone.
    fastest, bound = _return_speeds(arm, scene, res, rep)
    assert fastest <= bound, (fastest, bound)
    frames = np.arange(rep.release_frame, ret + 1)
    names = [b.name for b in arm.pose.bones]
    parents = [names.index(b.parent.name) if b.parent else -1 for b in arm.pose.bones]
    # And it falls back monotonically: the mean angle to the capture never grows by the instrument's
    # tolerance from one frame to the next.
    rot_r = quality.local_rotations(_evaluated(arm, scene, res.action, frames), parents)
    rot_c = quality.local_rotations(_evaluated(arm, scene, res.source, frames), parents)
    disp = quality.angle_between(rot_r, rot_c).mean(1)
    assert np.diff(disp).max() <= quality.RETURN_GROWTH_TOL_DEG and disp[0] > 1.0


def test_the_ball_flies_off_deflected_and_is_keyed_on_the_threat(walk):
    arm, scene, _thr, res, rep, _src, _baked, path_before = walk
    thr = res.flight          # the bake's flight object flies the threat's path; the Empty stays put
    sim = rep.simulation
    frames = np.arange(rep.contact_frame, rep.release_frame + 1)
    where = []
    for f in frames:
        scene.frame_set(int(f))
        where.append(np.array(thr.matrix_world.translation))
    i = np.searchsorted(sim.frames, frames)
    assert np.abs(np.array(where) - sim.ball_position[i]).max() * sim.metres_per_unit < 1e-4
    scene.frame_set(rep.return_frame)
    late = np.array(thr.matrix_world.translation)
    scene.frame_set(rep.return_frame - 1)
    v = (late - np.array(thr.matrix_world.translation)) * sim.metres_per_unit * sim.fps
    assert _angle(v, res.poses.threat.velocity) > 20.0
    # Free flight from the release under Blender's gravity, at the middle of that last frame interval.
    t = (rep.return_frame - 0.5 - rep.release_frame) / sim.fps
    expected = rep.ball_speed_m_s * np.array(rep.ball_direction) + np.array(scene.gravity) * t
    assert np.linalg.norm(v - expected) < 0.05, (v, expected)
    # Before the contact the path is the bake's.
    after = {k: co for k, co in action_keys(res.path_action, res.flight).items()}
    for k, co in path_before.items():
        keys = co.reshape(-1, 2)
        new = after[k].reshape(-1, 2)
        before_contact = keys[:, 0] < rep.contact_frame
        assert np.array_equal(new[:before_contact.sum()], keys[before_contact])


def test_the_users_action_is_untouched_and_the_bake_is_kept_outside_the_impact(walk):
    arm, _scene, _thr, res, rep, source_keys, baked, _ = walk
    assert action_keys(res.source, arm).keys() == source_keys.keys()
    assert all(np.array_equal(action_keys(res.source, arm)[k], v) for k, v in source_keys.items())
    now = action_keys(res.action, arm)
    for k, co in baked.items():
        keys, new = co.reshape(-1, 2), now[k].reshape(-1, 2)
        early = keys[:, 0] < rep.switch_frame
        assert np.array_equal(new[early], keys[early]), k


def test_two_runs_key_the_same(addon):
    keys = []
    for _ in range(2):
        arm, scene, thr, res = _bake(FIGHT, 60)
        rep = apply_impact(res, scene)
        assert rep.first_touched in ARMS
        keys.append((action_keys(res.action, arm), action_keys(res.path_action, res.flight)))
    for a, b in zip(keys[0], keys[1], strict=True):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_repeated_simulations_of_one_bake_are_identical(addon):
    """The tension schedule changes the springs' gains mid-simulation; ten simulations of the same bake
    still give bit-identical bodies on every frame (the gains must reach Bullet on the same step every
    time, whatever Blender's threads do)."""
    from anticipation_addon.adapters.ragdoll import simulate

    arm, scene, _thr, res = _bake(FIGHT, 60)
    impact = int(res.markers["impact"])
    runs = [simulate(arm, scene, res.action, res.poses.threat, impact, until_release=False).body_world
            for _ in range(10)]
    moved = np.linalg.norm(runs[0][-1, :, :3, 3] - runs[0][0, :, :3, 3], axis=-1).max()
    assert moved > 0.05, moved                        # the ball moved the body: a real simulation
    for r in runs[1:]:
        assert r.shape == runs[0].shape and np.array_equal(r, runs[0])


def test_the_tension_relaxes_on_schedule(addon, monkeypatch):
    """Section V-C's tension schedule reaches Bullet mid-simulation: tense until TENSE_S after the
    contact, then relaxing.  Against the same simulation with no relaxation the bodies are identical
    through the tense phase and yield visibly (more than 1 cm somewhere) once the gains fall."""
    from anticipation_addon.adapters.ragdoll import simulate
    from anticipation_addon.core import ragdoll as rd

    arm, scene, _thr, res = _bake(FIGHT, 60)
    impact = int(res.markers["impact"])
    relaxing = simulate(arm, scene, res.action, res.poses.threat, impact, until_release=False)
    monkeypatch.setattr(rd, "RELAXED_FREQUENCY_FRACTION", 1.0)
    tense = simulate(arm, scene, res.action, res.poses.threat, impact, until_release=False)
    assert relaxing.contact_frame is not None
    fps = scene.render.fps / scene.render.fps_base
    ramp = relaxing.predicted_contact + rd.TENSE_S * fps      # the first frame whose gains differ
    early = relaxing.frames <= np.floor(ramp)
    gap = np.linalg.norm(relaxing.body_world[..., :3, 3] - tense.body_world[..., :3, 3], axis=-1).max(axis=1)
    assert early.any() and np.array_equal(relaxing.body_world[early], tense.body_world[early])
    assert gap[~early].max() > 0.01, gap      # metres: the body world matrices are metric


def test_a_miss_changes_nothing(addon):
    """A ball that passes the character by (its collision point 1.5 m to the side of the head, on the
    same course) touches nothing: the bake's hold and return stay, no contact marker is added."""
    arm = import_clip(SNEAK)
    scene = bpy.context.scene
    thr = create_threat(arm, scene, frame=100, speed=26.0, startle=False, name="ball")
    side = np.array(thr.matrix_world)[:3, 0]          # the Empty's local X: across its course
    mpu = 0.01                                        # the sneaking clip is in centimetres
    thr.location = np.array(thr.location) + side / np.linalg.norm(side) * (1.5 / mpu)
    thr.anticipation_threat.keep_aimed = False
    res = bake_threat(thr, scene)
    before = action_keys(res.action, arm), action_keys(res.path_action, res.flight)
    marks = sorted((m.name, m.frame) for m in scene.timeline_markers)
    rep = apply_impact(res, scene)
    assert rep.contact_frame is None and rep.first_touched is None
    assert sorted((m.name, m.frame) for m in scene.timeline_markers) == marks
    after = action_keys(res.action, arm), action_keys(res.path_action, res.flight)
    for a, b in zip(before, after, strict=True):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_a_scenes_own_rigid_body_world_is_kept(addon):
    arm, scene, thr, res = _bake(WALK, 150)
    bpy.ops.rigidbody.world_add()
    bpy.ops.mesh.primitive_cube_add(location=(3.0, 0.0, 3.0))
    bpy.ops.rigidbody.object_add()
    rbw = scene.rigidbody_world
    rbw.point_cache.frame_start, rbw.point_cache.frame_end = 1, 60
    before, names = _rna_hash(scene), _data_names()
    rep = apply_impact(res, scene)
    assert rep.first_touched in ARMS
    assert _rna_hash(scene) == before
    assert _data_names() == names          # the result kept its name; nothing of the simulation is left


def test_search_without_a_library_or_an_unknown_transition_changes_nothing(addon):
    arm, scene, _thr, res = _bake(FIGHT, 90)
    before = action_keys(res.action, arm)
    for transition, words in (("search", "needs a reaction library"), ("fall", "must be one of")):
        with pytest.raises(ImpactError, match=words):
            apply_impact(res, scene, transition=transition)
    assert action_keys(res.action, arm).keys() == before.keys()


def test_the_command_line_bakes_the_impact_with_and_without_the_anticipation(cli_blends, tmp_path):
    src = cli_blends["clip"]
    counts = {}
    for flag in ((), ("--no-anticipation",)):
        out, rep_path = tmp_path / "out.blend", tmp_path / "rep.json"
        # Physics is the default: no --physics flag is needed.
        proc = run("bake", src, "-o", out, "--armature", CMU, "--new-threat", "target=head,frame=95,speed=26",
                   "--tension", "0.5", *flag, "--report", rep_path)
        assert proc.returncode == 0, proc.stderr
        rep = json.loads(rep_path.read_text())
        imp = rep["threats"][0]["impact"]
        assert rep["physics"] is True and "physics: threat" in proc.stdout
        assert imp["transition"] == "return" and imp["reaction"] is None
        counts[flag] = imp["first_touched"]
        assert imp["contact_frame"] is not None and imp["deflection_deg"] > 20.0
    assert counts[()] in ARMS and counts[("--no-anticipation",)] == "head"


@pytest.mark.parametrize("args, words", [
    (("--no-physics", "--tension", "0.5"), "--no-physics turns off"),
    (("--physics", "--no-physics"), "contradict"),
    (("--tension", "2"), "outside 0..1"),
    (("--physics", "--transition", "search"), "needs --reaction-library"),
    (("--transition", "return", "--reaction-library", "falls"), "not used by --transition return"),
    (("--transition", "search", "--reaction-library", "falls", "--impulse-threshold", "5"),
     "only by --transition auto"),
    (("--reaction-library", "falls"), "no action is in the reaction library"),
])
def test_the_command_lines_physics_flags_give_one_line_errors(cli_blends, tmp_path, args, words):
    proc = run("bake", cli_blends["clip"], "-o", tmp_path / "out.blend", *args)
    assert proc.returncode == 2 and words in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out.blend").exists()
