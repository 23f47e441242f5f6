"""The ragdoll engine of the dynamic response (Section V-C) on real clips, in Blender's rigid-body world.

A frontal head threat is baked (the anticipation raises the arms) and the impact is simulated from the
result: the ball is deflected by a forearm or hand (on the unmodified capture it hits the head), momentum
is accounted for, the struck segment moves along the ball, a medicine ball moves the trunk, more tension
yields less, nothing explodes, runs repeat exactly, a user's own rigid-body world is untouched, 50
simulations run in one process on both Blender versions, a miss has no contact, and a rig in centimetres
moves as the same rig in CMU units.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import subprocess
import textwrap

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import ROOT, clip_path, import_clip, reset_blender  # noqa: E402

from anticipation_addon import compat  # noqa: E402
from anticipation_addon.adapters import ragdoll as ar  # noqa: E402
from anticipation_addon.adapters.bake import bake_threat, create_threat  # noqa: E402
from anticipation_addon.adapters.threat_object import threat_from_object  # noqa: E402
from anticipation_addon.core import ragdoll as rd  # noqa: E402

WALK = "cmu_02_01_walk"          # 120 fps, CMU units
FIGHT = "eyesjapan_fighting-31-syotei-yokoyama"   # 30 fps, centimetres
ARMS = {"elbow_l", "elbow_r", "wrist_l", "wrist_r"}   # the forearm and hand bodies


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0)))


@dataclasses.dataclass
class Case:
    arm: object
    scene: object
    action: object        # the bake result
    capture: object       # the source action
    threat: object        # core Threat at the impact
    frame: int

    def run(self, ball=None, action=None, **kw) -> ar.RagdollResult:
        return ar.simulate(self.arm, self.scene, action or self.action, ball or rd.Ball.of(self.threat),
                           self.frame, **kw)


def _case(clip: str, frame: int, size: float | None = None) -> Case:
    arm = import_clip(clip)
    scene = bpy.context.scene
    capture = arm.animation_data.action
    thr = create_threat(arm, scene, frame=frame, speed=26.0, size=size, startle=False, name="ball")
    threat = threat_from_object(thr, scene)   # before the bake keys the Empty along its path
    res = bake_threat(thr, scene)
    return Case(arm, scene, res.action, capture, threat, frame)


@pytest.fixture(scope="module")
def walk(addon) -> Case:
    return _case(WALK, 95)


def _reference(case: Case, res: ar.RagdollResult, ball: rd.Ball, **kw) -> ar.RagdollResult:
    """The same simulation with the ball 5 m above its path (it touches nothing), as long as ``res``."""
    away = dataclasses.replace(ball, position=ball.position + np.array([0.0, 0.0, 5.0]))
    frames = len(res.frames) - 1.5     # max_s covers one frame fewer than the frames after the switch
    return case.run(away, switch_frame=res.switch_frame, max_s=frames / res.fps, until_release=False, **kw)


# ---------------------------------------------------------------------------------------------------
# The ragdoll itself
# ---------------------------------------------------------------------------------------------------

def test_bodies_carry_de_leva_masses_at_the_segments_centres(walk):
    res = walk.run()
    rag = res.ragdoll
    assert math.isclose(rag.mass.sum(), 70.0, rel_tol=1e-9)     # the rig's total mass (the default)
    # de Leva (1996) Table 4, male: upper arm 2.71 % of the mass, CM at 57.72 % from the shoulder;
    # forearm 1.62 %, 45.74 %; thigh 14.16 %, 40.95 %; shank 4.33 %, 44.59 %.  Joint centres from
    # Blender's own evaluation of the pose on the frame the ragdoll is built at.
    built = res.switch_frame - ar.PREROLL + 1
    compat.assign_action(walk.arm, walk.action)
    walk.scene.frame_set(built)
    mw = np.array(walk.arm.matrix_world)
    mpu = res.metres_per_unit

    def head(bone: str) -> np.ndarray:
        return (mw @ np.append(np.array(walk.arm.pose.bones[bone].head), 1.0))[:3] * mpu

    table = {"shoulder_l": ("LeftArm", "LeftForeArm", 0.0271, 0.5772),
             "elbow_r": ("RightForeArm", "RightHand", 0.0162, 0.4574),
             "hip_l": ("LeftUpLeg", "LeftLeg", 0.1416, 0.4095),
             "knee_r": ("RightLeg", "RightFoot", 0.0433, 0.4459)}
    for role, (a, b, mass, cm) in table.items():
        i = rag.roles.index(role)
        assert math.isclose(rag.mass[i], 70.0 * mass, rel_tol=1e-3), role
        expected = head(a) + cm * (head(b) - head(a))
        assert np.linalg.norm(rag.frame[i, :3, 3] - expected) < 1e-4, role


def test_a_frontal_volleyball_is_deflected_by_a_forearm_or_hand_and_the_capture_takes_it_on_the_head(walk):
    res = walk.run()
    assert res.first_touched in ARMS
    assert res.contact_frame is not None
    assert res.release_frame >= res.contact_frame + math.ceil(0.05 * res.fps)
    # Blender's ball: its direction of travel before the switch and after the release.
    v_in = walk.threat.velocity
    v_out = res.ball_velocity[-1]
    assert _angle(v_in, v_out) > 20.0
    # Without the anticipation (the same threat on the capture) the head takes it.
    bare = walk.run(action=walk.capture)
    assert bare.first_touched in {"head", "neck"}


def test_the_struck_segment_moves_along_the_ball_and_momentum_is_accounted_for(walk):
    ball = rd.Ball.of(walk.threat)
    res = walk.run(ball)
    ref = _reference(walk, res, ball)
    rag, fps = res.ragdoll, res.fps
    i = rag.roles.index(res.first_touched)
    d = walk.threat.direction
    moved = (res.body_world[-1, i, :3, 3] - ref.body_world[-1, i, :3, 3]) @ d
    assert moved > 0.03                      # m, along the ball's direction of travel
    # Momentum over the whole contact, from the frame interval before it to the last one (the release):
    # the ball's change (from Blender's positions, net of gravity) against the change of the bodies'
    # summed momentum, net of the same frames without the ball.
    def exchange(res, ref):
        a, b = max(res.contact_frame - res.switch_frame - 2, 0), len(res.frames) - 2
        p, p0 = rd.momentum(res.ragdoll, res.body_world, fps), rd.momentum(res.ragdoll, ref.body_world, fps)
        v = np.diff(res.ball_position * res.metres_per_unit, axis=0) * fps
        ball_change = ball.mass * (v[b] - v[a] - rd.GRAVITY_VECTOR * (b - a) / fps)
        return (p[b] - p[a]) - (p0[b] - p0[a]), ball_change

    body, ball_change = exchange(res, ref)
    assert np.linalg.norm(ball_change) > 0.3 * ball.mass * np.linalg.norm(ball.velocity)
    assert body @ d > 0.0
    # With the feet planted (kinematic) they take the rest, through the legs' joints: of the ball's
    # horizontal change, 18-45 % measured over the contact on this clip and the medicine ball, on
    # Blender 4.2 and 5.0.  (Vertically the planted feet push too: the body gains up to 3.4 N s upward
    # here that the ball did not give it, the floor's reaction through the legs.)
    assert np.linalg.norm((body + ball_change)[:2]) < 0.5 * np.linalg.norm(ball_change[:2])
    # With every body free nothing outside takes any: the bodies take all of it (0.0 % measured; 1 %
    # allows for Bullet's float32 state).
    free = walk.run(ball, kinematic=())
    body, ball_change = exchange(free, _reference(walk, free, ball, kinematic=()))
    assert np.linalg.norm(body + ball_change) < 0.01 * np.linalg.norm(ball_change)


def test_higher_tension_yields_less(walk):
    ball = rd.Ball.of(walk.threat)
    yields = []
    for tension in (0.1, 0.5, 0.9):
        res = walk.run(ball, tension=tension, max_s=0.15, until_release=False)
        ref = _reference(walk, res, ball, tension=tension)
        i = res.ragdoll.roles.index(res.first_touched)
        yields.append(float(np.linalg.norm(res.body_world[:, i, :3, 3] - ref.body_world[:, i, :3, 3],
                                           axis=-1).max()))
    assert yields[0] > yields[1] > yields[2] > 0.0, yields


def test_nothing_explodes_and_the_joints_hold(walk):
    res = walk.run()
    # The fastest joint motion measured in people, a pitcher's shoulder, is about 8000 deg/s (140 rad/s).
    assert rd.joint_angular_speeds(res.ragdoll, res.body_world, res.fps).max() < 140.0
    assert max(res.peak_speeds.values()) < np.linalg.norm(walk.threat.velocity)
    assert rd.joint_gaps(res.ragdoll, res.body_world).max() < 0.005   # m


def test_two_runs_give_identical_results(walk):
    a, b = walk.run(), walk.run()
    assert np.array_equal(a.body_world, b.body_world) and np.array_equal(a.bone_world, b.bone_world)
    assert np.array_equal(a.ball_position, b.ball_position) and a.release_frame == b.release_frame


def test_bones_follow_their_bodies_in_the_rig_units(walk):
    """On the switch frame, one dynamic step after the animation, the read-back bones lie where Blender
    evaluates the baked pose (within the step's motion), in the rig's units."""
    res = walk.run()
    compat.assign_action(walk.arm, walk.action)
    walk.scene.frame_set(res.switch_frame)
    mw = np.array(walk.arm.matrix_world)
    names = [b.name for b in walk.arm.pose.bones]
    blender = np.array([(mw @ np.array(walk.arm.pose.bones[n].matrix))[:3, 3] for n in names])
    err = np.linalg.norm(res.bone_world[0, :, :3, 3] - blender, axis=1) * res.metres_per_unit
    assert err.max() < 0.02, dict(zip(names, err.round(4), strict=True))


def test_the_bodies_and_the_ball_start_with_the_animations_velocity(walk):
    """The pre-roll hands the animated velocity over to the dynamic bodies: over the first dynamic frame
    the hips of the walking capture move as Blender's evaluation of it moves them, and the ball flies at
    its speed (its predicted contact comes after that frame)."""
    res = walk.run(action=walk.capture)
    assert res.predicted_contact >= res.switch_frame + 1
    speed = np.linalg.norm(res.ball_position[1] - res.ball_position[0]) * res.metres_per_unit * res.fps
    assert abs(speed - np.linalg.norm(walk.threat.velocity)) < 0.05
    compat.assign_action(walk.arm, walk.capture)
    mw = np.array(walk.arm.matrix_world)
    heads = []
    for f in (res.switch_frame, res.switch_frame + 1):
        walk.scene.frame_set(f)
        heads.append((mw @ np.array(walk.arm.pose.bones["Hips"].matrix))[:3, 3])
    hips = [b.name for b in walk.arm.pose.bones].index("Hips")
    v_anim = (heads[1] - heads[0]) * res.metres_per_unit * res.fps
    v_sim = (res.bone_world[1, hips, :3, 3] - res.bone_world[0, hips, :3, 3]) * res.metres_per_unit * res.fps
    assert np.linalg.norm(v_anim) > 0.5                    # m/s: the character walks
    # 20 % measured on both versions, the same with the feet free: the joints' springs and limits act
    # from the first dynamic step (the hips' vertical 0.13 m/s is not carried); a lost handover is 72 %.
    assert np.linalg.norm(v_sim - v_anim) < 0.25 * np.linalg.norm(v_anim)


def test_without_the_ball_the_springs_hold_the_anticipation_pose(walk):
    """The joints' springs rest at the pose the simulation starts from: with the ball away, every joint
    stays within 10 degrees of its starting relative rotation over 0.1 s (what moves it is gravity and
    the anticipation's own velocity at the switch)."""
    ball = rd.Ball.of(walk.threat)
    away = dataclasses.replace(ball, position=ball.position + np.array([0.0, 0.0, 5.0]))
    res = walk.run(away, max_s=0.1, until_release=False)
    rag = res.ragdoll
    p = np.where(rag.parents < 0, np.arange(len(rag)), rag.parents)
    rel = res.body_world[:, p, :3, :3].transpose(0, 1, 3, 2) @ res.body_world[:, :, :3, :3]
    start = rag.frame[p, :3, :3].transpose(0, 2, 1) @ rag.frame[:, :3, :3]
    turn = rel @ start.transpose(0, 2, 1)[None]
    angle = np.degrees(np.arccos(np.clip((np.einsum("fnii->fn", turn) - 1.0) / 2.0, -1.0, 1.0)))
    assert angle.max() < 10.0, dict(zip(rag.roles, angle.max(axis=0).round(1), strict=True))


def test_pose_channels_reproduce_the_bones(walk):
    """Keyable channels from the simulated bones give them back through forward kinematics."""
    from anticipation_addon.adapters.analysis import analyse
    from anticipation_addon.core.fk import world_matrices

    res = walk.run()
    model = analyse(walk.arm, walk.scene, frames=np.array([float(walk.frame)]), action=walk.action).model
    channels = res.pose_channels(model)
    again = res.object_matrix[None, None] @ world_matrices(model.skeleton, channels)
    # Within 1 mm, the issue's bound (measured 0.2 mm): the bodies' matrices come from Bullet in float32,
    # not exactly orthonormal, and the channels are exact rotations.
    assert np.abs(again[..., :3, 3] - res.bone_world[..., :3, 3]).max() * res.metres_per_unit < 1e-3
    assert np.abs(again[..., :3, :3] - res.bone_world[..., :3, :3]).max() < 1e-3


def test_an_impact_on_the_last_frame_simulates_past_the_end(walk):
    """The motion after the action's last frame is its last pose held (Blender's constant extrapolation)."""
    last = int(walk.capture.frame_range[1])
    ball = rd.Ball.of(walk.threat)
    away = dataclasses.replace(ball, position=ball.position + np.array([0.0, 0.0, 5.0]))
    res = ar.simulate(walk.arm, walk.scene, walk.capture, away, last, max_s=0.05, until_release=False)
    assert res.frames[0] == last - 1 and res.frames[-1] > last and np.isfinite(res.bone_world).all()


def test_a_ball_that_misses_touches_nothing(walk):
    ball = rd.Ball.of(walk.threat)
    side = np.cross(walk.threat.direction, [0.0, 0.0, 1.0])
    res = walk.run(dataclasses.replace(ball, position=ball.position + 2.0 * side / np.linalg.norm(side)))
    assert res.first_touched is None and res.contact_frame is None and res.release_frame is None
    assert res.predicted_contact is None
    assert np.allclose(res.impulse, 0.0)
    assert len(res.frames) < 0.5 * res.fps      # stopped once the ball was past


def test_bad_input_gets_a_clear_message(walk):
    with pytest.raises(ar.RagdollError, match="tension"):
        walk.run(tension=2.0)
    with pytest.raises(ar.RagdollError, match="outside the action"):
        ar.simulate(walk.arm, walk.scene, walk.action, walk.threat, 100000)
    with pytest.raises(ValueError, match="radius"):
        rd.Ball(0.0, 1.0, np.zeros(3), np.ones(3))


# ---------------------------------------------------------------------------------------------------
# On other clips and scenes (each resets Blender)
# ---------------------------------------------------------------------------------------------------

def test_a_medicine_ball_moves_the_trunk_along_it(addon):
    case = _case(WALK, 95, size=1.0)
    ball = rd.Ball.of(case.threat)
    assert math.isclose(ball.mass, 4.0, rel_tol=1e-6)
    res = case.run(ball)
    ref = _reference(case, res, ball)
    d = case.threat.direction
    for role in ("pelvis", "waist", "back"):
        i = res.ragdoll.roles.index(role)
        assert (res.body_world[-1, i, :3, 3] - ref.body_world[-1, i, :3, 3]) @ d > 0.005, role
    i = res.ragdoll.roles.index(res.first_touched)
    assert (res.body_world[-1, i, :3, 3] - ref.body_world[-1, i, :3, 3]) @ d > 0.1


def test_a_30_fps_clip_in_centimetres_deflects_too(addon):
    case = _case(FIGHT, 263)
    res = case.run()
    assert res.first_touched in ARMS
    assert _angle(case.threat.velocity, res.ball_velocity[-1]) > 20.0
    assert rd.joint_gaps(res.ragdoll, res.body_world).max() < 0.005


def _rna_hash(scene) -> str:
    """The scene's rigid-body world: its settings, cache settings and state, members, and the cached
    positions of its objects on every cached frame."""
    rbw = scene.rigidbody_world
    parts = []
    for struct in (rbw, rbw.point_cache, rbw.effector_weights):
        for p in struct.bl_rna.properties:
            if p.identifier in {"rna_type"} or p.type in {"POINTER", "COLLECTION"}:
                continue
            v = getattr(struct, p.identifier)
            parts.append((p.identifier, tuple(v) if hasattr(v, "__len__") and not isinstance(v, str) else v))
    parts.append(tuple(o.name for o in rbw.collection.objects))
    parts.append(rbw.collection.name)
    for f in range(rbw.point_cache.frame_start, rbw.point_cache.frame_end + 1, 5):
        scene.frame_set(f)
        parts.append(tuple(tuple(np.round(np.array(o.matrix_world), 6).ravel())
                           for o in rbw.collection.objects))
    scene.frame_set(1)
    return hashlib.sha256(repr(parts).encode()).hexdigest()


def _data_names() -> dict:
    return {k: sorted(x.name for x in getattr(bpy.data, k))
            for k in ("objects", "meshes", "actions", "collections", "scenes", "materials")}


def test_a_users_rigid_body_world_and_file_are_untouched(addon):
    case = _case(WALK, 95)
    scene = case.scene
    bpy.ops.rigidbody.world_add()
    bpy.ops.mesh.primitive_cube_add(location=(0.0, 0.0, 3.0))
    bpy.ops.rigidbody.object_add()
    bpy.ops.mesh.primitive_plane_add(size=10.0)
    bpy.ops.rigidbody.object_add(type="PASSIVE")
    rbw = scene.rigidbody_world
    rbw.point_cache.frame_start, rbw.point_cache.frame_end = 1, 60
    with bpy.context.temp_override(scene=scene, point_cache=rbw.point_cache):
        bpy.ops.ptcache.bake(bake=True)
    assert rbw.point_cache.is_baked
    before, names = _rna_hash(scene), _data_names()
    frame = scene.frame_current
    res = case.run()
    assert res.first_touched is not None
    assert scene.frame_current == frame and bpy.context.window.scene == scene
    assert _rna_hash(scene) == before
    assert _data_names() == names
    assert scene.rigidbody_world.point_cache.is_baked


_MANY = textwrap.dedent("""
    import os, sys
    sys.path[:0] = [{root!r}, os.path.join({root!r}, "tests")]
    import bpy, numpy as np
    from conftest import import_clip
    from anticipation_addon.adapters.analysis import analyse
    from anticipation_addon.adapters import ragdoll as ar
    from anticipation_addon.core import ragdoll as rd
    arm = import_clip("cmu_02_01_walk")
    scene = bpy.context.scene
    a = analyse(arm, scene, frames=np.array([95.0]))
    mpu = a.model.metres_per_unit
    facing, _left = a.model.frame(a.world[0])
    head = a.model.points(a.world[0])["head"][0] * mpu
    ball = rd.Ball(0.105, 0.27, head + 0.25 * facing[0], -26.0 * facing[0])
    touched = set()
    for k in range(50):
        res = ar.simulate(arm, scene, arm.animation_data.action, ball, 95, max_s=0.03)
        touched.add(res.first_touched)
    print("done", len(bpy.data.objects), len(bpy.data.scenes), sorted(map(str, touched)), flush=True)
    os._exit(0)
""")


@pytest.mark.parametrize("venv", [".venv", ".venv42"])
def test_fifty_simulations_in_one_process_do_not_crash(venv, tmp_path):
    python = ROOT / venv / "bin" / "python"
    if not python.exists():
        pytest.skip(f"no {venv} interpreter")
    clip_path(WALK)
    script = tmp_path / "many.py"
    script.write_text(_MANY.format(root=str(ROOT)))
    out = subprocess.run([str(python), str(script)], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}, cwd=str(tmp_path))
    assert out.returncode == 0, out.stderr[-2000:]
    line = [x for x in out.stdout.splitlines() if x.startswith("done")]
    assert line and line[0].startswith("done 1 1 "), out.stdout[-2000:]   # only the armature, one scene
    assert "None" not in line[0]


def _import_scaled(clip: str, scale: float):
    reset_blender()
    bpy.ops.import_anim.bvh(filepath=str(clip_path(clip)), global_scale=scale, update_scene_fps=True,
                            update_scene_duration=True)
    return bpy.context.object


def test_a_rig_in_centimetres_moves_as_the_same_rig_in_cmu_units(addon):
    case = _case(WALK, 95)
    ball = rd.Ball.of(case.threat)
    cmu = case.run(ball, action=case.capture)
    cmu_bones = cmu.bone_world[..., :3, 3] * cmu.metres_per_unit
    arm = _import_scaled(WALK, 0.056444 / 0.01)   # the same motion, 1 unit = 1 cm
    cm = ar.simulate(arm, bpy.context.scene, arm.animation_data.action, ball, 95)
    assert math.isclose(cm.metres_per_unit * 0.056444 / 0.01, cmu.metres_per_unit, rel_tol=1e-4)
    assert cm.first_touched == cmu.first_touched and cm.contact_frame == cmu.contact_frame
    n = min(len(cm.frames), len(cmu.frames))
    assert n >= 4
    # Blender stores both in float32: positions of about 13 m from the origin carry 1e-6 relative error.
    assert np.abs(cm.body_world[:n, :, :3, 3] - cmu.body_world[:n, :, :3, 3]).max() < 0.001
    assert np.abs(cm.bone_world[:n, :, :3, 3] * cm.metres_per_unit - cmu_bones[:n]).max() < 0.001
