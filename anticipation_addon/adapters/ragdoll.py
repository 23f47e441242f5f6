"""The dynamic response in Blender's rigid-body world (Section V-C): build, run, read back, clean up.

:func:`simulate` makes the character a physically simulated body at the impact:

* it reads the motion to start from (a bake result or the capture) around the impact frame
  (:func:`.analysis.analyse`) and builds the ragdoll (:mod:`..core.ragdoll`: bodies, masses, joints);
* it builds, with the data API, a rigid-body world of its own in a **temporary scene** (never the user's;
  it is the window's scene while it steps, so that its depsgraph is the active one): one convex-hull
  capsule per body with its origin at the body's centre of mass, one collision collection per body
  (bodies never collide with each other, the ball collides with all), a GENERIC_SPRING (SPRING2) joint per
  parent and child with the tension schedule keyed on its springs, and the ball a sphere with its radius
  and mass.  Everything is in metres, kilograms and seconds whatever the rig's units (a copy of the
  character scaled by its metres per unit), so a rig in centimetres and one in CMU units move alike;
* the feet planted on the switch frame stay planted: kinematic along the animation while it keeps them
  on the ground, then held where they were (a foot lifted meanwhile would drag the leg after it);
* the bodies and the ball follow their animated paths as kinematic bodies for :data:`PREROLL` frames and
  turn dynamic a frame or more before the predicted contact (at the latest the frame before the impact),
  so each starts with its animated velocity, and the springs rest at the anticipation pose (Bullet builds
  the world, and each joint's frames in its two bodies, on the second pre-roll frame);
* it steps the world frame by frame (``scene.frame_set``), reading every body's matrix with one
  ``foreach_get`` per frame, for the delay and on until the ball's contacts end (or ``max_s``);
* it removes the temporary scene and everything made for it (scene first: removing a body or a
  constraint while its world exists crashes Blender 5.0), and returns plain numpy data
  (:class:`RagdollResult`): each bone's world matrix per simulated frame, the ball's path, the contact,
  impulse and release.

The user's scenes, their rigid-body worlds, objects and caches are never touched: nothing of the
simulation is linked to them and nothing is left in the file.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import bpy
import numpy as np

from .. import compat
from ..core import ragdoll as rd
from ..core.fk import channels_from_pose_matrices
from ..core.rig import RigModel
from ..core.rotations import matrices_to_quaternions
from ..core.skeleton import PoseChannels
from ..core.threat import Threat
from ..core.vec import affine_inverse
from .analysis import analyse
from .rig_read import RigError, scene_fps

#: Substep length (s) the default substeps per frame aim at: 5 substeps at 120 fps, 20 at 30 fps.
SUBSTEP_S: float = 1.0 / 600.0
#: Bullet's solver iterations per substep.  On cmu_02_01_walk at 120 fps (volleyball, 26 m/s) 5 keep the
#: joint gap at 0.25 cm (10: 0.17 cm) and the same forearm struck, but on the Eyes, JAPAN fighter at 30 fps
#: (frame 263, a foot landing at the switch) 5 leave 0.61 cm at the knee on the first frame, 10 0.18 cm;
#: fewer substeps (2 or 3 a frame) keep the walk's gap under 0.5 cm too but make higher tension no longer
#: yield less and the keys miss the bodies by 0.4 mm.
SOLVER_ITERATIONS: int = 10
#: Restitution of the ball (a volleyball bounces back at about 0.7 of its speed off a hard floor) and
#: of the bodies (soft tissue); Bullet multiplies the two.
BALL_RESTITUTION: float = 0.7
BODY_RESTITUTION: float = 0.5
FRICTION: float = 0.5
#: Collision margin of the convex hulls (m): Bullet grows each hull by it.
MARGIN_M: float = 0.002
_COLLECTIONS = 20   # Blender's collision collections
#: Kinematic frames before the switch: Bullet builds the world at the cache's start + 1, so a body needs one
#: more kinematic step after that to carry its animated velocity into the first dynamic frame.
PREROLL = 3


class RagdollError(ValueError):
    """A simulation that cannot be run; the message says why.  Nothing was changed."""


@dataclass
class RagdollResult:
    """What :func:`simulate` computed (plain numpy; nothing of the simulation is left in Blender).

    Attributes:
        frames: (F,) the simulated scene frames, from the switch to physics to the last one stepped.
        bone_world: (F, B, 4, 4) every bone's world matrix on those frames, the rig's units.
        body_world: (F, N, 4, 4) every body's world matrix (origin at its centre of mass), metres.
        ragdoll: the bodies and joints (:class:`..core.ragdoll.Ragdoll`).
        ball_position: (F, 3) the ball's centre, the rig's units (world axes).
        ball_velocity: (F, 3) the ball's velocity over the interval ending on each frame, m/s.
        first_touched: the role of the body the ball touched first, None if it missed.
        contact_frame, release_frame: scene frames of the first contact and of the release (None).
        impulse: (3,) the ball's momentum change over the contact (beyond gravity's), N s.
        peak_speeds: role -> the body's highest centre-of-mass speed, m/s.
        switch_frame: the first dynamic frame; predicted_contact: the frame (fractional) at which the ball
            in free flight would meet the animated body, None if it would miss.
        substeps, iterations: the solver settings used.
        timings_s: ``prepare`` (reading the motion, the ragdoll, the predicted contact), ``build`` (the
            world), ``simulate`` (stepping and reading every frame, pre-roll included), ``stepping`` (of
            which Blender's ``frame_set`` alone), ``readback`` (contact, bone matrices from the bodies),
            ``cleanup`` (removing the scene and its data), ``total``.
    """

    frames: np.ndarray
    bone_world: np.ndarray
    body_world: np.ndarray
    ragdoll: rd.Ragdoll
    ball_position: np.ndarray
    ball_velocity: np.ndarray
    first_touched: str | None
    contact_frame: int | None
    release_frame: int | None
    impulse: np.ndarray
    peak_speeds: dict[str, float]
    switch_frame: int
    predicted_contact: float | None
    substeps: int
    iterations: int
    metres_per_unit: float
    fps: float
    object_matrix: np.ndarray
    timings_s: dict[str, float] = field(default_factory=dict)

    def pose_channels(self, model: RigModel) -> PoseChannels:
        """Pose channels that reproduce :attr:`bone_world` on the rig of ``model``, ready to key."""
        arm_space = affine_inverse(self.object_matrix)[None, None] @ self.bone_world
        return channels_from_pose_matrices(model.skeleton, arm_space, self.frames)


def _ball(threat: Threat | rd.Ball) -> rd.Ball:
    if isinstance(threat, rd.Ball):
        return threat
    if isinstance(threat, Threat):
        try:
            return rd.Ball.of(threat)
        except ValueError as exc:
            raise RagdollError(str(exc)) from None
    raise RagdollError(f"the threat must be a Threat or a ragdoll Ball, not {type(threat).__name__}")


#: The capsule hull's unit template, per end: two rings of 8 (the equator and 45 degrees toward the pole),
#: then the pole; as (end index, ring cosine, ring sine, x, y) per vertex.
_RING = np.arange(8) * (2.0 * math.pi / 8.0)
_CAPSULE_TEMPLATE = np.array(
    [row for e in (0, 1)
     for row in [(e, math.cos(lat), math.sin(lat), math.cos(a), math.sin(a))
                 for lat in (0.0, math.pi / 4.0) for a in _RING] + [(e, 0.0, 1.0, 0.0, 0.0)]])


def _capsule_mesh(name: str, ends: np.ndarray, radius: float) -> bpy.types.Mesh:
    """A mesh whose convex hull is the capsule around ``ends`` (2, 3) of ``radius`` (vertices only)."""
    axis = ends[1] - ends[0]
    length = float(np.linalg.norm(axis))
    z = axis / length if length > 1e-9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = _CAPSULE_TEMPLATE
    end = t[:, 0].astype(int)
    sign = np.where(end == 0, -1.0, 1.0)
    verts = (ends[end] + radius * (t[:, 1:2] * (t[:, 3:4] * x + t[:, 4:5] * y)
                                   + (sign * t[:, 2])[:, None] * z))
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(len(verts))
    mesh.vertices.foreach_set("co", verts.astype(np.float32).ravel())
    mesh.update()
    return mesh


def _key(obj: bpy.types.Object, action_name: str,
         curves: list[tuple[str, int, np.ndarray, np.ndarray]]) -> bpy.types.Action:
    """A new action on ``obj`` with (data path, index, frames, values) curves, keys CONSTANT."""
    action = bpy.data.actions.new(action_name)
    writer = compat.FCurveWriter(action, obj)
    for path, index, frames, values in curves:
        fc = writer.new(path, index, "")
        fc.keyframe_points.add(len(frames))
        co = np.empty(2 * len(frames))
        co[0::2], co[1::2] = frames, values
        fc.keyframe_points.foreach_set("co", co)
        fc.keyframe_points.foreach_set("interpolation", [0] * len(frames))
        fc.update()
    compat.assign_action(obj, action, writer.slot)
    return action


def _quaternions(m: np.ndarray) -> np.ndarray:
    """(F, 4) sign-continuous unit quaternions (w, x, y, z) of rotation matrices (F, 3, 3)."""
    q = matrices_to_quaternions(m)
    flip = np.ones(len(q))
    flip[1:] = np.where(np.einsum("ij,ij->i", q[1:], q[:-1]) < 0.0, -1.0, 1.0)
    return q * np.cumprod(flip)[:, None]     # each flips when it turns away from the one before, flipped


def _transform_curves(mats: np.ndarray, frames: np.ndarray) -> list:
    q = _quaternions(mats[:, :3, :3])
    out = [("location", k, frames, mats[:, k, 3]) for k in range(3)]
    return out + [("rotation_quaternion", k, frames, q[:, k]) for k in range(4)]


class _World:
    """The temporary scene, its rigid-body world and everything made for it; :meth:`remove` takes it all
    away (the scene first)."""

    def __init__(self, scene: bpy.types.Scene) -> None:
        self.scene = bpy.data.scenes.new("Anticipation Ragdoll")
        self.scene.render.fps = scene.render.fps
        self.scene.render.fps_base = scene.render.fps_base
        self.objects: list = []
        self.meshes: list = []
        self.actions: list = []
        self.collections: list = []
        with bpy.context.temp_override(scene=self.scene):
            bpy.ops.rigidbody.world_add()
        self.rbw = self.scene.rigidbody_world
        if self.rbw is None:
            raise RagdollError("Blender could not add a rigid-body world to the temporary scene")
        self.bodies = self._collection("Anticipation Ragdoll Bodies")
        self.joints = self._collection("Anticipation Ragdoll Joints")
        self.rbw.collection = self.bodies
        self.rbw.constraints = self.joints

    def _collection(self, name: str) -> bpy.types.Collection:
        col = bpy.data.collections.new(name)
        self.scene.collection.children.link(col)
        self.collections.append(col)
        return col

    def body(self, name: str, mesh: bpy.types.Mesh) -> bpy.types.Object:
        ob = bpy.data.objects.new(name, mesh)
        ob.rotation_mode = "QUATERNION"
        self.bodies.objects.link(ob)
        self.objects.append(ob)
        self.meshes.append(mesh)
        return ob

    def joint(self, name: str) -> bpy.types.Object:
        ob = bpy.data.objects.new(name, None)
        self.joints.objects.link(ob)
        self.objects.append(ob)
        return ob

    def remove(self) -> None:
        bpy.data.scenes.remove(self.scene)
        for ob in self.objects:
            bpy.data.objects.remove(ob)
        for me in self.meshes:
            bpy.data.meshes.remove(me)
        for ac in self.actions:
            bpy.data.actions.remove(ac)
        for col in self.collections:
            bpy.data.collections.remove(col)


def _rigid(ob: bpy.types.Object, mass: float, groups: list[bool], shape: str, restitution: float) -> None:
    rb = ob.rigid_body
    rb.type = "ACTIVE"
    rb.collision_shape = shape
    rb.mass = float(mass)
    rb.friction = FRICTION
    rb.restitution = restitution
    rb.linear_damping = 0.0
    rb.angular_damping = 0.0
    rb.use_deactivation = False
    rb.use_margin = True
    rb.collision_margin = MARGIN_M
    rb.collision_collections = groups


def default_substeps(fps: float) -> int:
    """Bullet substeps per frame at ``fps``: substeps of about :data:`SUBSTEP_S`."""
    return max(1, int(math.ceil(1.0 / (fps * SUBSTEP_S) - 1e-3)))


def _check_settings(tension: float, delay_s: float, max_s: float, substeps: int | None,
                    iterations: int) -> None:
    """RagdollError on a tension outside 0..1, a negative delay, no simulated time, or no steps."""
    if not (math.isfinite(tension) and 0.0 <= tension <= 1.0):
        raise RagdollError(f"tension must be between 0 and 1, not {tension}")
    if not (delay_s >= 0.0 and max_s > 0.0 and math.isfinite(delay_s) and math.isfinite(max_s)):
        raise RagdollError(f"delay ({delay_s} s) must be >= 0 and the longest simulation ({max_s} s) > 0")
    if iterations < 1 or (substeps is not None and substeps < 1):
        raise RagdollError("substeps and iterations must be at least 1")


def _hold_lifted_feet(rag: rd.Ragdoll, bodies_anim: np.ndarray, planted: dict[str, np.ndarray],
                      i_s: int) -> None:
    """A kinematic foot planted on the switch frame stays where it is once the animation lifts it."""
    for i in np.flatnonzero(rag.kinematic):
        side = planted.get(rag.roles[i][-1])
        if side is not None and side[i_s]:
            lift = np.flatnonzero(~side[i_s:])
            if len(lift):
                bodies_anim[i_s + lift[0]:, i] = bodies_anim[i_s + lift[0] - 1, i]


def simulate(arm: bpy.types.Object, scene: bpy.types.Scene, action: bpy.types.Action,
             threat: Threat | rd.Ball, impact_frame: int, *, tension: float = 0.5, delay_s: float = 0.05,
             max_s: float = 0.5, substeps: int | None = None, iterations: int = SOLVER_ITERATIONS,
             switch_frame: int | None = None, until_release: bool = True,
             kinematic: tuple[str, ...] | None = None) -> RagdollResult:
    """Simulate the impact of ``threat`` on ``arm`` moving by ``action`` at ``impact_frame`` (Section V-C).

    Args:
        arm: the armature; ``action``: the motion to start from (a bake result or the capture).
        scene: the scene whose frame rate the simulation steps at (left untouched).
        threat: a :class:`..core.threat.Threat` or a :class:`..core.ragdoll.Ball` (metres, kg, m/s) at the
            impact frame.
        tension: the controller's tension, 0 (relaxed) to 1 (tense) (:func:`..core.ragdoll.frequency_of`).
        delay_s: the least time simulated after the contact; ``max_s``: the most after the switch.
        substeps: Bullet substeps per frame (default: substeps of about :data:`SUBSTEP_S`);
        iterations: solver iterations.
        switch_frame: the first dynamic frame (default: a frame before the predicted contact, at the
            latest the frame before the impact).
        kinematic: the roles whose bodies follow the animation throughout; default: the feet planted on
            the switch frame (:attr:`.analysis.Analysis.support`), which hold the character up during
            the short simulation (a swinging foot is simulated); ``()`` simulates every body.
        until_release: stop once the contacts have ended (at least ``delay_s`` after the first); False
            simulates the whole ``max_s``.

    RagdollError (nothing changed) on bad input.
    """
    t0 = time.perf_counter()
    ball = _ball(threat)
    _check_settings(tension, delay_s, max_s, substeps, iterations)
    fps = scene_fps(scene)
    first, last = (int(round(v)) for v in action.frame_range)
    if not first <= impact_frame <= last:
        raise RagdollError(f"the impact frame {impact_frame} is outside the action {action.name!r} "
                           f"(frames {first}-{last})")
    n_max = max(1, int(math.ceil(max_s * fps)))
    lead = int(math.ceil(0.25 * fps)) + PREROLL + 2    # frames before the impact the contact may come
    frames = np.arange(impact_frame - lead, impact_frame + n_max + PREROLL + 2, dtype=float)
    try:
        analysis = analyse(arm, scene, frames=frames, action=action)
    except RigError as exc:
        raise RagdollError(str(exc)) from None
    model = analysis.model
    mpu = model.metres_per_unit
    world_units = np.asarray(analysis.world, float)
    world_m, scale = rd.metric(world_units, mpu)
    tau = (frames - impact_frame) / fps

    # The switch: a frame (or more) before the ball in free flight meets the animated body.
    i_imp = lead
    probe = rd.build(model, world_units[i_imp], kinematic or ())
    t_hit = rd.predict_contact(probe, probe.body_matrices(world_m), ball, tau)
    predicted = None if t_hit is None else impact_frame + t_hit * fps
    if switch_frame is None:
        s = impact_frame - 1 if predicted is None else min(impact_frame - 1, int(math.floor(predicted)) - 1)
        switch_frame = max(int(frames[0]) + PREROLL, s)
    if not frames[0] + PREROLL <= switch_frame <= impact_frame + n_max:
        raise RagdollError(f"the switch frame {switch_frame} is outside the simulated window")
    i_s = int(switch_frame - frames[0])
    planted = analysis.support.planted
    if kinematic is None:
        kinematic = tuple(f"ankle_{s}" for s, p in sorted(planted.items()) if p[i_s])
    start = i_s - PREROLL
    end = min(len(frames) - 1, i_s + n_max)
    rag = rd.build(model, world_units[start + 1], kinematic)    # the pose Bullet builds its joints at
    bodies_anim = rag.body_matrices(world_m)
    _hold_lifted_feet(rag, bodies_anim, planted, i_s)
    substeps = substeps or default_substeps(fps)
    t_prep = time.perf_counter()

    window = bpy.context.window
    if window is None:
        raise RagdollError("the ragdoll needs a window to step its scene in (Blender follows the bodies' "
                           "animated paths only in the window's scene); none is open")
    world = _World(scene)
    user_scene = window.scene
    try:
        window.scene = world.scene   # its depsgraph is then the active one, which Bullet reads from
        timings = _run(world, rag, ball, bodies_anim, frames, tau, start, i_s, end, fps, tension, delay_s,
                       substeps, iterations, predicted, until_release)
        sim_bodies, ball_pos, n_done, t_built, t_sim, stepping = timings
    finally:
        t_clean = time.perf_counter()
        window.scene = user_scene
        world.remove()
        t_cleaned = time.perf_counter()

    sl = slice(i_s, i_s + n_done)
    sim_frames = frames[sl]
    contact = rd.contact(rag, sim_bodies, ball, ball_pos, fps, int(math.ceil(delay_s * fps)))
    bones_m = rd.bone_world(rag, sim_bodies, world_m[sl], model.skeleton.parents)
    bone_world = rd.from_metric(bones_m, scale[sl], mpu)
    vel = np.zeros_like(ball_pos)
    vel[1:] = np.diff(ball_pos, axis=0) * fps
    _, v_start = ball.path(tau[i_s:i_s + 1])
    vel[0] = v_start[0]
    peaks = rd.peak_speeds(sim_bodies, fps)
    t_end = time.perf_counter()

    def frame_of(i: int | None) -> int | None:
        return None if i is None else int(sim_frames[i])

    return RagdollResult(
        frames=sim_frames, bone_world=bone_world, body_world=sim_bodies, ragdoll=rag,
        ball_position=ball_pos / mpu, ball_velocity=vel,
        first_touched=None if contact.body is None else rag.roles[contact.body],
        contact_frame=frame_of(contact.frame), release_frame=frame_of(contact.release),
        impulse=contact.impulse, peak_speeds={r: float(v) for r, v in zip(rag.roles, peaks, strict=True)},
        switch_frame=int(switch_frame), predicted_contact=predicted, substeps=int(substeps),
        iterations=int(iterations), metres_per_unit=mpu, fps=fps,
        object_matrix=np.asarray(model.skeleton.object_matrix, float),
        timings_s={"prepare": t_prep - t0, "build": t_built - t_prep, "simulate": t_sim - t_built,
                   "stepping": stepping, "readback": t_end - t_cleaned, "cleanup": t_cleaned - t_clean,
                   "total": t_end - t0})


def _place(ob: bpy.types.Object, m: np.ndarray) -> None:
    """Put ``ob`` where its animation starts (Bullet builds its world from the objects' own matrices)."""
    ob.location = m[:3, 3].tolist()
    ob.rotation_quaternion = _quaternions(m[None, :3, :3])[0].tolist()


def _set_gains(dg: bpy.types.Depsgraph, joints: list[tuple[int, bpy.types.Object]],
               gains: np.ndarray) -> None:
    """Give the joints' springs ``gains`` (stiffness|damping, N, 3) before the next step (Section V-C, the
    tension schedule).  They are written to the constraints evaluated in ``dg`` (the simulating scene's),
    whose setters hand them to Bullet's live constraints at once (the originals hold no live
    constraint)."""
    stiff, damp = gains
    for i, e in joints:
        c = e.evaluated_get(dg).rigid_body_constraint
        for k, a in enumerate("xyz"):
            setattr(c, f"spring_stiffness_ang_{a}", float(stiff[i, k]))
            setattr(c, f"spring_damping_ang_{a}", float(damp[i, k]))


def _run(world: _World, rag: rd.Ragdoll, ball: rd.Ball, bodies_anim: np.ndarray, frames: np.ndarray,
         tau: np.ndarray, start: int, i_s: int, end: int, fps: float, tension: float, delay_s: float,
         substeps: int, iterations: int, predicted: float | None, until_release: bool):
    """Build the bodies, joints and ball in ``world`` and step it from ``frames[start]`` to at most
    ``frames[end]``; (body matrices, ball centres (m), frames stepped from the switch, build end time,
    simulation end time)."""
    sc, rbw = world.scene, world.rbw
    f0, fs, fe = int(frames[start]), int(frames[i_s]), int(frames[end])
    sc.frame_start, sc.frame_end = f0, fe
    rbw.point_cache.frame_start = f0
    rbw.point_cache.frame_end = fe
    rbw.substeps_per_frame = int(substeps)
    rbw.solver_iterations = int(iterations)
    n = len(rag)
    kin_frames = frames[start:i_s + 1]   # keyed through the switch frame (its key is not followed)
    # The first frame holds the second's pose: Bullet builds the world (and each joint's frames in its
    # two bodies) on the second frame from the bodies' matrices of either frame, so they must agree.
    bodies_anim = bodies_anim.copy()
    bodies_anim[start] = bodies_anim[start + 1]
    all_frames = frames[start:end + 1]
    objs = []
    for i, role in enumerate(rag.roles):
        ob = world.body(f"AR.{role}", _capsule_mesh(f"AR.{role}", rag.ends[i], float(rag.radius[i])))
        groups = [False] * _COLLECTIONS
        groups[i % _COLLECTIONS] = True
        _rigid(ob, rag.mass[i], groups, "CONVEX_HULL", BODY_RESTITUTION)
        if rag.kinematic[i]:
            ob.rigid_body.kinematic = True
            curves = _transform_curves(bodies_anim[start:end + 1, i], all_frames)
        else:
            curves = _transform_curves(bodies_anim[start:i_s + 1, i], kin_frames)
            curves.append(("rigid_body.kinematic", 0, np.array([fs - 1, fs], float), np.array([1.0, 0.0])))
        world.actions.append(_key(ob, f"AR.{role}", curves))
        _place(ob, bodies_anim[start, i])
        objs.append(ob)
    # The ball: kinematic along its free flight, dynamic from the switch.
    mesh = bpy.data.meshes.new("AR.ball")
    r = ball.radius
    mesh.from_pydata([(r, 0, 0), (-r, 0, 0), (0, r, 0), (0, -r, 0), (0, 0, r), (0, 0, -r)], [], [])
    bob = world.body("AR.ball", mesh)
    _rigid(bob, ball.mass, [True] * _COLLECTIONS, "SPHERE", BALL_RESTITUTION)
    pos, _ = ball.path(tau[start:i_s + 1])
    pos[0] = pos[1]
    world.actions.append(_key(bob, "AR.ball", [("location", k, kin_frames, pos[:, k]) for k in range(3)]
                              + [("rigid_body.kinematic", 0, np.array([fs - 1, fs], float),
                                  np.array([1.0, 0.0]))]))
    bob.location = pos[0].tolist()
    # Joints, their springs at the schedule's first gains.  The schedule is not keyed: Blender's
    # animation system writes keyed spring gains straight into Bullet from its own evaluation thread, so
    # a keyed change reaches the step of its own frame or of the next one, whichever thread runs first
    # (two runs then differed by up to 1 mm on a loaded machine).  :func:`_set_gains` writes them from
    # this thread between the frames instead.
    contact_s = 0.0 if predicted is None else max(0.0, (predicted - fs) / fps)
    sched = rd.tension_schedule(tension, contact_s)
    key_frames = np.array([fs + t * fps for t, _w in sched])
    gains = np.array([rag.gains(w) for _t, w in sched])     # (keys, stiffness|damping, N, 3)
    stiff0, damp0 = gains[0]
    joints = []
    for i in np.flatnonzero(rag.parents >= 0):
        e = world.joint(f"AR.joint.{rag.roles[i]}")
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rag.joint_basis[i], rag.anchor[i]
        e.matrix_world = m.T.tolist()
        c = e.rigid_body_constraint
        c.type = "GENERIC_SPRING"
        c.spring_type = "SPRING2"
        c.object1, c.object2 = objs[rag.parents[i]], objs[i]
        c.disable_collisions = True
        for k, a in enumerate("xyz"):
            setattr(c, f"use_limit_lin_{a}", True)
            setattr(c, f"limit_lin_{a}_lower", 0.0)
            setattr(c, f"limit_lin_{a}_upper", 0.0)
            setattr(c, f"use_limit_ang_{a}", True)
            setattr(c, f"limit_ang_{a}_lower", float(rag.lower[i, k]))
            setattr(c, f"limit_ang_{a}_upper", float(rag.upper[i, k]))
            setattr(c, f"use_spring_ang_{a}", True)
            setattr(c, f"spring_stiffness_ang_{a}", float(stiff0[i, k]))
            setattr(c, f"spring_damping_ang_{a}", float(damp0[i, k]))
        joints.append((int(i), e))
    t_built = time.perf_counter()

    order = [ob.name for ob in world.bodies.objects]
    idx = np.array([order.index(ob.name) for ob in objs + [bob]])
    buf = np.empty(16 * len(order), np.float32)
    n_frames = end - i_s + 1
    out = np.empty((n_frames, len(order), 4, 4))
    delay = int(math.ceil(delay_s * fps))
    done = n_frames
    stepping = 0.0
    per_frame = rd.scheduled(key_frames, gains, np.arange(f0, fe + 1))
    now = gains[0]
    for f, g in zip(range(f0, fe + 1), per_frame, strict=True):
        if not np.array_equal(g, now):
            _set_gains(sc.view_layers[0].depsgraph, joints, g)
            now = g
        t = time.perf_counter()
        sc.frame_set(f)
        stepping += time.perf_counter() - t
        if f < fs:
            continue
        k = f - fs
        world.bodies.objects.foreach_get("matrix_world", buf)
        out[k] = buf.reshape(-1, 4, 4).transpose(0, 2, 1)[idx]
        if until_release and k >= delay and rd.may_stop(rag, out[:k + 1, :n], ball, out[:k + 1, n, :3, 3],
                                                        fps, delay):
            done = k + 1
            break
    t_sim = time.perf_counter()
    return out[:done, :n], out[:done, n, :3, 3].copy(), done, t_built, t_sim, stepping


