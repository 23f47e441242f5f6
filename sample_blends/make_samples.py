"""Build the project's sample scenes from content this script authors itself.

    .venv/bin/python sample_blends/make_samples.py               # writes guard.blend and walk.blend here
    .venv/bin/python sample_blends/make_samples.py -o DIR        # ... into DIR instead
    .venv/bin/python sample_blends/make_samples.py --bvh CLIP.bvh -o CLIP.blend   # a user's own capture

The committed samples must open in every supported Blender (4.2 LTS to 5.0), and files saved by 5.0 do
not open in 4.2, so on 5.0 the script re-runs itself with the project's 4.2 venv (``.venv42``) when there
is one; ``--here`` saves with the running Blender instead.

Each sample is the Rigify human meta-rig (``bpy.ops.object.armature_human_metarig_add()``, in metres,
facing -Y) renamed "Mannequin", with a procedurally authored 120 fps action:

* ``guard``: about 4 s of a standing fighting guard: hands up by the chin, weight shifting side to side,
  breathing in the chest and clavicles, and one small step (the lead foot lifts, moves 20 cm forward and
  replants, then the pelvis follows).
* ``walk``: about 4 s (8 steps) of a straight walk at 1.3 m/s along -Y, with pelvis bob, sway, list and
  yaw, counter-rotating chest and arm swing.

The legs are always solved by two-bone IK (:func:`anticipation_addon.core.ik.two_bone_ik`) towards fixed
ankle targets while the pelvis moves, so a foot on the ground does not slide; the guard's arms are IK
chains too (hand targets in front of the face, elbows down).  A capsule mannequin mesh (one capsule per
major bone, rigid vertex-group weights, an Armature modifier), a ground plane, a camera and a sun make a
Workbench render readable.  Everything is deterministic: no random numbers, no time stamps.

With ``--bvh`` the capture is imported with Blender's own BVH importer (scene fps and range from the file)
and the same kind of mannequin is bound to its bones (sized by the project's role mapping when it can map
the rig, otherwise one capsule per long bone), with ground, camera and sun scaled to the character.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from anticipation_addon.adapters.action_io import write_action  # noqa: E402
from anticipation_addon.adapters.armature import skeleton_from_armature  # noqa: E402
from anticipation_addon.core.ik import chain_rotations, two_bone_ik  # noqa: E402
from anticipation_addon.core.skeleton import PoseChannels  # noqa: E402

FPS = 120
DURATION_S = 4.0
RIG_NAME = "Mannequin"
BODY_NAME = "Mannequin Body"
#: Bones the authored actions key (the hands at rest, so every mapped bone has keys).  Everything else
#: (heels, fingers, face) follows its parent.
SPINE = ("spine", "spine.001", "spine.002", "spine.003", "spine.004", "spine.005", "spine.006")
KEYED = SPINE + tuple(f"{b}.{s}" for s in "LR" for b in ("shoulder", "upper_arm", "forearm", "hand", "thigh",
                                                          "shin", "foot", "toe"))
BODY_COLOR = (0.72, 0.70, 0.66, 1.0)
FACE_COLOR = (0.25, 0.25, 0.28, 1.0)
GROUND_COLOR = (0.80, 0.80, 0.78, 1.0)
WORLD_COLOR = (0.80, 0.83, 0.87)


# --------------------------------------------------------------------------------------------------------
# Scene set-up
# --------------------------------------------------------------------------------------------------------

def reset() -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)


def add_metarig() -> bpy.types.Object:
    """The Rigify human meta-rig (bundled with Blender; Rigify is enabled first if the operator is absent)."""
    if not hasattr(bpy.types, "OBJECT_OT_armature_human_metarig_add"):
        import addon_utils

        addon_utils.enable("rigify", default_set=True, persistent=False)
    bpy.ops.object.armature_human_metarig_add()
    obj = bpy.context.object
    obj.name = RIG_NAME
    obj.data.name = RIG_NAME
    return obj


def set_scene_timing(scene: bpy.types.Scene, n_frames: int) -> None:
    scene.render.fps = FPS
    scene.render.fps_base = 1.0
    scene.frame_start = 1
    scene.frame_end = n_frames
    scene.frame_current = 1


# --------------------------------------------------------------------------------------------------------
# Rest rig and pose maths (armature space; the meta-rig object sits at the origin, unscaled)
# --------------------------------------------------------------------------------------------------------

class RestRig:
    """Rest data of the armature in armature space, and the FK of world-delta rotations.

    A pose is given as a world-space *delta* rotation per bone (``D[b]``, a length-F scipy Rotation): the
    bone's armature-space orientation is ``D[b] * rest[b]``.  Bones without an entry inherit their parent's
    delta (their local rotation is the identity).  The root bone also has a head position.
    """

    def __init__(self, obj: bpy.types.Object) -> None:
        self.parent = {b.name: (b.parent.name if b.parent else None) for b in obj.data.bones}
        self.head = {b.name: np.array(b.head_local) for b in obj.data.bones}
        self.tail = {b.name: np.array(b.tail_local) for b in obj.data.bones}
        self.rest_rot = {b.name: Rotation.from_matrix(np.array(b.matrix_local)[:3, :3])
                         for b in obj.data.bones}

    def length(self, name: str) -> float:
        return float(np.linalg.norm(self.tail[name] - self.head[name]))

    def delta(self, D: dict[str, Rotation], name: str, n: int) -> Rotation:
        while name is not None and name not in D:
            name = self.parent[name]
        return D[name] if name is not None else Rotation.identity(n)

    def head_world(self, D: dict[str, Rotation], root_pos: np.ndarray, name: str) -> np.ndarray:
        """(F, 3) the head of bone ``name`` for the pose (``root_pos`` is the root bone's head)."""
        p = self.parent[name]
        if p is None:
            return root_pos
        n = len(root_pos)
        return self.head_world(D, root_pos, p) + self.delta(D, p, n).apply(self.head[name] - self.head[p])

    def tail_world(self, D: dict[str, Rotation], root_pos: np.ndarray, name: str) -> np.ndarray:
        n = len(root_pos)
        offset = self.tail[name] - self.head[name]
        return self.head_world(D, root_pos, name) + self.delta(D, name, n).apply(offset)

    def local_rotation(self, D: dict[str, Rotation], name: str, n: int) -> Rotation:
        """The pose-bone rotation (in the bone's rest frame) that gives the delta ``D[name]``."""
        p = self.parent[name]
        dp = self.delta(D, p, n) if p is not None else Rotation.identity(n)
        r = self.rest_rot[name]
        return r.inv() * dp.inv() * self.delta(D, name, n) * r

    def root_location(self, root: str, root_pos: np.ndarray) -> np.ndarray:
        """Pose-bone location of the root bone (in its rest frame) that puts its head at ``root_pos``."""
        return self.rest_rot[root].inv().apply(root_pos - self.head[root])


def slerp_to(a: Rotation, b: Rotation, w: float) -> Rotation:
    """Per-frame interpolation ``a -> b`` by weight ``w`` (0 gives a, 1 gives b)."""
    return a * Rotation.from_rotvec((a.inv() * b).as_rotvec() * w)


def rot(axis: str, angle: np.ndarray | float, n: int) -> Rotation:
    """Rotation about an armature axis by ``angle`` radians, broadcast to ``n`` frames."""
    v = np.zeros((n, 3))
    v[:, "xyz".index(axis)] = np.broadcast_to(angle, (n,))
    return Rotation.from_rotvec(v)


def minjerk(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def bump(s: np.ndarray) -> np.ndarray:
    """0 at both ends with zero slope, 1 in the middle."""
    s = np.clip(s, 0.0, 1.0)
    return 16.0 * s * s * (1.0 - s) * (1.0 - s)


def solve_leg(rig: RestRig, D: dict[str, Rotation], root_pos: np.ndarray, side: str,
              ankle: np.ndarray, foot_rot: Rotation, pole: np.ndarray) -> np.ndarray:
    """Two-bone IK of a leg to a fixed ankle target; fills D for thigh, shin and foot.  Returns reached."""
    thigh, shin, foot = f"thigh.{side}", f"shin.{side}", f"foot.{side}"
    hip = rig.head_world(D, root_pos, thigh)
    knee, end, reached = two_bone_ik(hip, rig.length(thigh), rig.length(shin), ankle, pole=pole)
    q_up, q_lo = chain_rotations(rig.head[thigh], rig.head[shin], rig.head[foot], hip, knee, end, pole=pole)
    D[thigh] = Rotation.from_quat(q_up[:, [1, 2, 3, 0]])
    D[shin] = Rotation.from_quat(q_lo[:, [1, 2, 3, 0]])
    D[foot] = foot_rot
    return reached


def solve_arm(rig: RestRig, D: dict[str, Rotation], root_pos: np.ndarray, side: str,
              hand: np.ndarray, pole: np.ndarray) -> np.ndarray:
    """Two-bone IK of an arm (Section V-A) to a hand target with the elbow towards ``pole``."""
    upper, fore, hand_bone = f"upper_arm.{side}", f"forearm.{side}", f"hand.{side}"
    shoulder = rig.head_world(D, root_pos, upper)
    elbow, wrist, reached = two_bone_ik(shoulder, rig.length(upper), rig.length(fore), hand, pole=pole)
    q_up, q_lo = chain_rotations(rig.head[upper], rig.head[fore], rig.head[hand_bone], shoulder, elbow, wrist,
                                 pole=pole)
    D[upper] = Rotation.from_quat(q_up[:, [1, 2, 3, 0]])
    D[fore] = Rotation.from_quat(q_lo[:, [1, 2, 3, 0]])
    return reached


def spine_chain(D: dict[str, Rotation], pelvis: Rotation, chest: Rotation, head: Rotation) -> None:
    """Spread the pelvis -> chest turn over the three spine bones and the chest -> head turn over the neck."""
    D["spine"] = pelvis
    D["spine.001"] = slerp_to(pelvis, chest, 1.0 / 3.0)
    D["spine.002"] = slerp_to(pelvis, chest, 2.0 / 3.0)
    D["spine.003"] = chest
    D["spine.004"] = slerp_to(chest, head, 0.5)
    D["spine.005"] = slerp_to(chest, head, 0.75)
    D["spine.006"] = head


def clavicles(D: dict[str, Rotation], chest: Rotation, elevation: np.ndarray) -> None:
    """Raise both clavicles by ``elevation`` radians (a shrug): the lateral ends move up."""
    n = len(elevation)
    D["shoulder.L"] = chest * rot("y", -elevation, n)
    D["shoulder.R"] = chest * rot("y", elevation, n)


def sole_points(rig: RestRig, D: dict[str, Rotation], root_pos: np.ndarray, side: str) -> np.ndarray:
    """(F, 3, 3) heel, ball and toe-tip points of a foot (the mannequin's sole is at their height)."""
    heel = f"heel.02.{side}"
    heel_mid = 0.5 * (rig.head_world(D, root_pos, heel) + rig.tail_world(D, root_pos, heel))
    return np.stack([heel_mid, rig.head_world(D, root_pos, f"toe.{side}"),
                     rig.tail_world(D, root_pos, f"toe.{side}")], axis=1)


# --------------------------------------------------------------------------------------------------------
# The two authored motions
# --------------------------------------------------------------------------------------------------------

def author_guard(rig: RestRig, t: np.ndarray) -> tuple[dict[str, Rotation], np.ndarray, dict]:
    """A standing fighting guard with weight shift, breathing and one 20 cm step of the lead (left) foot."""
    n = len(t)
    ankle_z = rig.head["foot.L"][2]
    # Feet: left (lead) foot forward, right foot back, a bit wider than the hips; toes turned to the right.
    lead0 = np.array([0.15, -0.10, ankle_z])
    rear = np.array([-0.15, 0.17, ankle_z])
    step = np.array([0.0, -0.20, 0.0])
    t0, t1 = 1.75, 2.15  # the lead foot is in the air between these times
    s = (t - t0) / (t1 - t0)
    swing = (s > 0.0) & (s < 1.0)
    lead = lead0 + minjerk(s)[:, None] * step
    lead[:, 2] += 0.07 * bump(s)
    lead_pitch = 0.25 * bump(s) * (1.0 - 2.0 * s)
    lead_rot = rot("z", np.radians(-10.0), n) * rot("x", lead_pitch * swing, n)
    rear_rot = rot("z", np.radians(-30.0), n)

    # Pelvis: sway side to side, onto the rear foot before the step, then forward over the new base.
    keys_t = [0.0, 0.6, 1.2, 1.65, 2.15, 2.7, 3.3, 4.0]
    px = CubicSpline(keys_t, [0.00, 0.03, -0.02, -0.10, -0.09, 0.01, 0.035, 0.0], bc_type="clamped")(t)
    py = CubicSpline(keys_t, [0.075, 0.075, 0.08, 0.10, 0.085, -0.02, -0.025, -0.025], bc_type="clamped")(t)
    breath = np.sin(2.0 * np.pi * t / 2.5)  # an alert breathing rate, 24 per minute
    pz = 0.955 + 0.004 * breath - 0.008 * np.sin(np.pi * np.clip((t - 1.6) / 1.2, 0, 1))
    root_pos = np.stack([px, py, pz], axis=1)
    # Bladed stance: pelvis turned 15 deg to the right (clockwise seen from above); it lists with the shift.
    pelvis = rot("z", np.radians(-15.0) + 0.03 * np.sin(2 * np.pi * t / 1.9), n) * rot("y", -0.35 * px, n) \
        * rot("x", np.radians(4.0), n)
    chest = rot("z", np.radians(-9.0), n) * rot("x", np.radians(9.0) - np.radians(1.6) * breath, n)
    head = rot("x", np.radians(-3.0) + np.radians(1.0) * breath, n)

    D: dict[str, Rotation] = {}
    spine_chain(D, pelvis, chest, head)
    clavicles(D, chest, np.radians(5.0) + np.radians(2.0) * breath)

    # Hands up in front of the face, in the chest's frame so they follow the body; a small guard motion.
    chest_pos = rig.head_world(D, root_pos, "spine.003")
    wobble = 2 * np.pi * t / 1.3
    lead_hand = np.array([0.10, -0.36, 0.17]) + 0.012 * np.stack(
        [np.sin(wobble), np.cos(wobble), 0.6 * np.sin(2 * wobble)], axis=1)
    rear_hand = np.array([-0.10, -0.25, 0.20]) + 0.008 * np.stack(
        [np.sin(wobble + 1), np.zeros(n), np.cos(wobble + 1)], axis=1)
    reached_arms = [
        solve_arm(rig, D, root_pos, "L", chest_pos + chest.apply(lead_hand), chest.apply([0.5, 0.0, -1.0])),
        solve_arm(rig, D, root_pos, "R", chest_pos + chest.apply(rear_hand), chest.apply([-0.5, 0.1, -1.0])),
    ]
    forward = rot("z", np.radians(-10.0), n).apply([0.0, -1.0, 0.0])
    reached_legs = [
        solve_leg(rig, D, root_pos, "L", lead, lead_rot, forward),
        solve_leg(rig, D, root_pos, "R", np.broadcast_to(rear, (n, 3)), rear_rot, forward),
    ]
    report = {"stance": {"L": ~swing, "R": np.ones(n, bool)},
              "reached": np.all(reached_arms + reached_legs, axis=0)}
    return D, root_pos, report


def max_pelvis_height(rig: RestRig, D: dict[str, Rotation], root_xy: np.ndarray,
                      ankles: dict[str, np.ndarray], margin: float) -> np.ndarray:
    """(F,) highest pelvis (root head) height at which both legs reach their ankles with ``margin``."""
    n = len(root_xy)
    base = np.column_stack([root_xy, np.zeros(n)])
    allowed = np.full(n, np.inf)
    for side, ankle in ankles.items():
        hip = rig.head_world(D, base, f"thigh.{side}")  # the hip with the pelvis at height 0
        reach = margin * (rig.length(f"thigh.{side}") + rig.length(f"shin.{side}"))
        horizontal2 = np.sum((hip[:, :2] - ankle[:, :2]) ** 2, axis=1)
        vertical = np.sqrt(np.maximum(reach**2 - horizontal2, 0.0))
        allowed = np.minimum(allowed, ankle[:, 2] - hip[:, 2] + vertical)
    return allowed


def author_walk(rig: RestRig, t: np.ndarray, speed: float = 1.3, cycle: float = 1.0,
                duty: float = 0.6) -> tuple[dict[str, Rotation], np.ndarray, dict]:
    """A straight walk along -Y at ``speed`` m/s: ``cycle`` s per stride (two steps), stance ``duty``.

    Each stance rolls over the foot like a real one: heel strike with the toes up (the foot turns about the
    heel onto the ground), flat foot, then heel rise about the ball with the toes staying flat on the floor.
    Whatever touches the floor stays where it touched.  The pelvis is as high as the legs allow.
    """
    n = len(t)
    phase = 2.0 * np.pi * t / cycle  # left foot mid-stance at phase 0, right at pi
    y0 = rig.head["spine"][1]
    # Pelvis: sway over the stance foot, yaw the swing hip forward, list to the swing side.
    px = 0.022 * np.cos(phase)
    py = y0 - speed * t
    yaw = np.radians(6.0) * np.sin(phase)
    pelvis = rot("z", yaw, n) * rot("y", -np.radians(3.0) * np.cos(phase), n) * rot("x", np.radians(3.0), n)
    chest = rot("z", -0.6 * yaw, n) * rot("x", np.radians(4.0), n)
    head = rot("x", np.radians(-2.0), n)

    D: dict[str, Rotation] = {}
    spine_chain(D, pelvis, chest, head)
    clavicles(D, chest, np.radians(1.5) * np.sin(2.0 * phase))

    ankle_rest = rig.head["foot.L"]
    heel_rest = 0.5 * (rig.head["heel.02.L"] + rig.tail["heel.02.L"])
    ball_rest = rig.head["toe.L"]
    pitch_on, pitch_off = np.radians(-10.0), np.radians(28.0)  # toes up at heel strike, heel up at toe-off
    stance_of: dict[str, np.ndarray] = {}
    ankles: dict[str, np.ndarray] = {}
    feet: dict[str, tuple[Rotation, Rotation]] = {}
    for side, offset, x_sign in (("L", 0.0, 1.0), ("R", 0.5, -1.0)):
        flip = np.array([x_sign, 1.0, 1.0])  # the right foot is the left one mirrored in X
        heel_off, ball_off = (heel_rest - ankle_rest) * flip, (ball_rest - ankle_rest) * flip
        toe_out = rot("z", x_sign * np.radians(5.0), n)
        # Touch-down k happens at offset + k*cycle - duty*cycle/2; the flat foot is under the hip at
        # mid-stance (offset + k*cycle); it swings to the next plant in (1 - duty) * cycle.
        since = t - offset + 0.5 * duty * cycle
        k = np.floor(since / cycle)
        u = since - k * cycle
        stance = u < duty * cycle
        sigma = np.clip(u / (duty * cycle), 0.0, 1.0)
        s = np.where(stance, 0.0, (u - duty * cycle) / ((1.0 - duty) * cycle))
        plant = np.column_stack([np.full(n, x_sign * 0.085), ankle_rest[1] - speed * (offset + k * cycle),
                                 np.full(n, ankle_rest[2])])
        nxt = plant + [0.0, -speed * cycle, 0.0]

        def rolled(flat_ankle: np.ndarray, pivot_off: np.ndarray, pitch: np.ndarray,
                   yaw_rot: Rotation = toe_out) -> tuple[np.ndarray, Rotation]:
            """Ankle and foot rotation of a foot pitched by ``pitch`` about a point on its sole."""
            foot = yaw_rot * rot("x", pitch, n)
            pivot = flat_ankle + yaw_rot.apply(pivot_off)
            return pivot - foot.apply(pivot_off), foot

        heel_pitch = pitch_on * (1.0 - minjerk(sigma / 0.15))
        ball_pitch = pitch_off * minjerk((sigma - 0.6) / 0.4)
        a_heel, r_heel = rolled(plant, heel_off, heel_pitch)
        a_ball, r_ball = rolled(plant, ball_off, ball_pitch)
        late = sigma > 0.5
        a_stance = np.where(late[:, None], a_ball, a_heel)
        # Swing: from the toe-off pose at this plant to the heel-strike pose at the next one.
        a_off, _ = rolled(plant, ball_off, np.full(n, pitch_off))
        a_on, _ = rolled(nxt, heel_off, np.full(n, pitch_on))
        a_swing = a_off + (a_on - a_off) * minjerk(s)[:, None]
        a_swing[:, 2] += 0.075 * np.sin(np.pi * s)
        swing_pitch = pitch_off + (pitch_on - pitch_off) * minjerk(s)
        ankle = np.where(stance[:, None], a_stance, a_swing)
        pitch = np.where(stance, np.where(late, ball_pitch, heel_pitch), swing_pitch)
        foot_rot = toe_out * rot("x", pitch, n)
        # The toes stay flat on the floor while the heel rises, then return to the foot's line in the air.
        toe_pitch = np.where(stance, np.where(late, 0.0, pitch), pitch * minjerk(s / 0.45))
        toe_rot = toe_out * rot("x", toe_pitch, n)
        ankles[side], feet[side], stance_of[side] = ankle, (foot_rot, toe_rot), stance

    # The pelvis as high as the legs allow (knees never locked), bobbing up at each mid-stance.
    bob = 0.022 * np.cos(2.0 * phase)
    allowed = max_pelvis_height(rig, D, np.column_stack([px, py]), ankles, margin=0.997)
    pz = bob + np.min(allowed - bob)
    root_pos = np.column_stack([px, py, pz])
    reached = []
    for side in "LR":
        forward = rot("z", yaw, n).apply([0.0, -1.0, 0.0])
        reached.append(solve_leg(rig, D, root_pos, side, ankles[side], feet[side][0], forward))
        D[f"toe.{side}"] = feet[side][1]

    # Arms hang and swing opposite to the legs, elbows back, a little more bent on the forward swing.
    for side, x_sign, sign in (("L", 1.0, 1.0), ("R", -1.0, -1.0)):
        swing = np.radians(18.0) * sign * np.sin(phase)
        d = 0.535 - 0.012 * (1.0 + np.sin(phase) * sign)
        direction = np.stack([np.full(n, 0.14 * x_sign), -np.sin(swing), -np.cos(swing)], axis=1)
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        shoulder = rig.head_world(D, root_pos, f"upper_arm.{side}")
        target = shoulder + chest.apply(direction * d[:, None])
        reached.append(solve_arm(rig, D, root_pos, side, target, chest.apply([0.3 * x_sign, 1.0, -0.3])))
    return D, root_pos, {"stance": stance_of, "reached": np.all(reached, axis=0)}


# --------------------------------------------------------------------------------------------------------
# Writing the action (the project's writer: keyframe_points.add + foreach_set, 4.2 and 4.4+/5.0 actions)
# --------------------------------------------------------------------------------------------------------

def pose_channels(rig: RestRig, arm: bpy.types.Object, frames: np.ndarray, D: dict[str, Rotation],
                  root_pos: np.ndarray) -> PoseChannels:
    """The world-delta pose as pose-bone channels for every bone (the root bone carries the location)."""
    names = skeleton_from_armature(arm).names
    pose = PoseChannels.rest_pose(len(names), frames)
    n = len(frames)
    for i, bone in enumerate(names):
        pose.rotation[:, i] = rig.local_rotation(D, bone, n).as_quat()[:, [3, 0, 1, 2]]
    pose.location[:, names.index("spine")] = rig.root_location("spine", root_pos)
    return pose


# --------------------------------------------------------------------------------------------------------
# The capsule mannequin
# --------------------------------------------------------------------------------------------------------

def capsule(a: np.ndarray, b: np.ndarray, r: float, seg: int = 16, rings: int = 4
            ) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    """Vertices and faces of a capsule of radius ``r`` around segment a-b (a sphere if a == b)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    axis = b - a
    length = float(np.linalg.norm(axis))
    z = axis / length if length > 1e-9 else np.array([0.0, 0.0, 1.0])
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, helper)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    profile = [(r * np.sin(p), r * np.cos(p)) for p in np.linspace(-np.pi / 2, 0, rings + 1)[1:]]
    profile += [(length + r * np.sin(p), r * np.cos(p)) for p in np.linspace(0, np.pi / 2, rings + 1)[:-1]]
    ang = np.linspace(0, 2 * np.pi, seg, endpoint=False)
    ring_dirs = np.cos(ang)[:, None] * x + np.sin(ang)[:, None] * y
    verts = [a - r * z]
    for h, rad in profile:
        verts.extend(a + h * z + rad * ring_dirs)
    verts.append(a + (length + r) * z)
    faces: list[tuple[int, ...]] = []
    n_rings = len(profile)
    for i in range(seg):
        faces.append((0, 1 + (i + 1) % seg, 1 + i))
    for k in range(n_rings - 1):
        base0, base1 = 1 + k * seg, 1 + (k + 1) * seg
        for i in range(seg):
            j = (i + 1) % seg
            faces.append((base0 + i, base0 + j, base1 + j, base1 + i))
    top = len(verts) - 1
    last = 1 + (n_rings - 1) * seg
    for i in range(seg):
        faces.append((last + i, last + (i + 1) % seg, top))
    return np.array(verts), faces


def metarig_capsules(rig: RestRig) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
    """(bone, a, b, radius) capsules sized for the meta-rig, in its rest pose (metres)."""
    h, tl = rig.head, rig.tail
    out = [
        ("spine", np.array([-0.085, 0.03, 1.04]), np.array([0.085, 0.03, 1.04]), 0.105),
        ("spine.001", h["spine.001"] + [0, 0, 0.02], tl["spine.001"] - [0, 0, 0.01], 0.11),
        ("spine.002", h["spine.002"], tl["spine.002"], 0.12),
        ("spine.003", np.array([-0.075, 0.01, 1.53]), np.array([0.075, 0.01, 1.53]), 0.125),
        ("spine.004", h["spine.004"] - [0, 0, 0.02], tl["spine.005"], 0.05),
        ("spine.006", np.array([0.0, -0.035, 1.835]), np.array([0.0, -0.035, 1.885]), 0.095),
    ]
    for s, sign in (("L", 1.0), ("R", -1.0)):
        hand_dir = (tl[f"hand.{s}"] - h[f"hand.{s}"]) / rig.length(f"hand.{s}")
        out += [
            (f"shoulder.{s}", h[f"shoulder.{s}"] + [0.02 * sign, 0.03, -0.01], tl[f"shoulder.{s}"], 0.042),
            (f"upper_arm.{s}", h[f"upper_arm.{s}"], tl[f"upper_arm.{s}"], 0.05),
            (f"forearm.{s}", h[f"forearm.{s}"], tl[f"forearm.{s}"], 0.042),
            (f"hand.{s}", h[f"hand.{s}"] + 0.04 * hand_dir, h[f"hand.{s}"] + 0.07 * hand_dir, 0.042),
            (f"thigh.{s}", h[f"thigh.{s}"], tl[f"thigh.{s}"], 0.075),
            (f"shin.{s}", h[f"shin.{s}"], tl[f"shin.{s}"], 0.055),
            (f"foot.{s}", np.array([0.098 * sign, 0.04, 0.036]), h[f"toe.{s}"] + [0, 0, 0.012], 0.036),
            (f"toe.{s}", h[f"toe.{s}"] + [0, -0.01, 0.008], tl[f"toe.{s}"] + [0, 0, 0.004], 0.024),
        ]
    return out


#: Capsule radius of each role as a fraction of the character's height (a generic BVH mannequin).
ROLE_RADIUS = {
    "pelvis": 0.055, "waist": 0.058, "back": 0.065, "neck": 0.026, "head": 0.052,
    "clavicle": 0.02, "shoulder": 0.027, "elbow": 0.023, "wrist": 0.022,
    "hip": 0.04, "knee": 0.03, "ankle": 0.02, "toe": 0.013,
}


def _chain_successor() -> dict[str, str]:
    """Each role's next role down its chain (pelvis -> waist -> back ..., clavicle -> shoulder ...)."""
    from anticipation_addon.core.roles import ARM_L, ARM_R, LEG_L, LEG_R, SPINE

    out = {}
    for chain in (SPINE, ARM_L, ARM_R, LEG_L, LEG_R):
        for a, b in zip(chain, chain[1:], strict=False):
            out[a] = b
    out["pelvis"] = "waist"
    return out


def generic_capsules(obj: bpy.types.Object, height: float) -> list[tuple[str, np.ndarray, np.ndarray, float]]:
    """Capsules for any humanoid armature: by role when the project's mapper maps it, else per long bone.

    With a role map each mapped bone gets a capsule from its head to the head of the next mapped bone
    down its chain (so twist and share bones in between, as in CC_Base rigs, leave no gaps), and the
    pelvis a capsule across the hips.
    """
    bones = obj.data.bones
    out = []
    try:
        from anticipation_addon.adapters.armature import skeleton_from_armature
        from anticipation_addon.core.mapping import auto_map

        role_map = auto_map(skeleton_from_armature(obj))
    except Exception as exc:  # a rig the mapper cannot map (or no mapper): one capsule per long bone
        print(f"make_samples: no role map ({exc}); one capsule per bone")
        role_map = None
    if not role_map:
        for b in bones:
            if b.length >= 0.04 * height:
                out.append((b.name, np.array(b.head_local), np.array(b.tail_local), 0.025 * height))
        return out
    successor = _chain_successor()
    head = {b.name: np.array(b.head_local) for b in bones}

    def ancestors(name: str) -> set[str]:
        out_, b = set(), bones[name].parent
        while b is not None:
            out_.add(b.name)
            b = b.parent
        return out_

    for role, names in role_map.items():
        base = role.rsplit("_", 1)[0] if role.endswith(("_l", "_r")) else role
        r = ROLE_RADIUS.get(base, 0.02) * height
        nxt = successor.get(role)
        while nxt is not None and not role_map.get(nxt):
            nxt = successor.get(nxt)
        for k, name in enumerate(names):
            b = bones[name]
            targets = names[k + 1:] + (role_map.get(nxt, [])[:1] if nxt else [])
            targets = [t for t in targets if name in ancestors(t)]
            a = head[name]
            c = head[targets[0]] if targets else np.array(b.tail_local)
            if base == "head":
                up = c - a
                length = np.linalg.norm(up)
                up = up / length if length > 1e-9 * height else np.array([0.0, 0.0, 1.0])
                a, c = a + up * 0.07 * height, a + up * 0.09 * height
            out.append((name, a, c, r))
    if role_map.get("hip_l") and role_map.get("hip_r") and role_map.get("pelvis"):
        out.append((role_map["pelvis"][0], head[role_map["hip_l"][0]], head[role_map["hip_r"][0]],
                    ROLE_RADIUS["pelvis"] * height))
    return out


def make_material(name: str, color: tuple[float, float, float, float]) -> bpy.types.Material:
    mat = bpy.data.materials.new(name)
    mat.diffuse_color = color
    return mat


def build_mannequin(arm: bpy.types.Object, caps: list[tuple[str, np.ndarray, np.ndarray, float]],
                    nose: tuple[str, np.ndarray, float] | None = None) -> bpy.types.Object:
    """One mesh of capsules, each rigidly weighted to its bone, deformed by an Armature modifier."""
    verts, faces, groups = [], [], {}
    parts = list(caps) + ([(nose[0], nose[1], nose[1], nose[2])] if nose else [])
    face_material = []
    for k, (bone, a, b, r) in enumerate(parts):
        v, f = capsule(a, b, r)
        base = sum(len(x) for x in verts)
        groups.setdefault(bone, []).extend(range(base, base + len(v)))
        verts.append(v)
        faces += [tuple(i + base for i in face) for face in f]
        face_material += [1 if (nose and k == len(parts) - 1) else 0] * len(f)
    mesh = bpy.data.meshes.new(BODY_NAME)
    mesh.from_pydata(np.concatenate(verts).tolist(), [], faces)
    mesh.materials.append(make_material("Mannequin", BODY_COLOR))
    mesh.materials.append(make_material("Mannequin Face", FACE_COLOR))
    mesh.polygons.foreach_set("material_index", face_material)
    if hasattr(mesh, "shade_smooth"):
        mesh.shade_smooth()
    else:
        mesh.polygons.foreach_set("use_smooth", [True] * len(mesh.polygons))
    mesh.update()
    body = bpy.data.objects.new(BODY_NAME, mesh)
    bpy.context.scene.collection.objects.link(body)
    body.color = BODY_COLOR
    body.parent = arm
    body.matrix_parent_inverse = Matrix.Identity(4)
    for bone in sorted(groups):
        vg = body.vertex_groups.new(name=bone)
        vg.add(groups[bone], 1.0, "REPLACE")
    mod = body.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    mod.use_vertex_groups = True
    return body


# --------------------------------------------------------------------------------------------------------
# Ground, camera, light, render settings
# --------------------------------------------------------------------------------------------------------

def look_at(obj: bpy.types.Object, target: np.ndarray) -> None:
    direction = Vector(target) - obj.location
    obj.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()


def dress_scene(scene: bpy.types.Scene, unit: float, ground_z: float, center: np.ndarray,
                cam_offset: np.ndarray, follow: tuple[bpy.types.Object, str, tuple[bool, bool, bool]] | None,
                lens: float = 50.0) -> None:
    """Ground plane, camera (optionally following a bone), sun, world and Workbench settings.

    ``unit`` is one metre in scene units; ``cam_offset`` is the camera position relative to ``center``.
    """
    # A grid, not one big quad: Workbench's shadows on a single 80 m quad show a spurious dark triangle.
    size, cells = 40.0 * unit, 16
    ticks = np.linspace(-size, size, cells + 1)
    gx, gy = np.meshgrid(ticks + center[0], ticks + center[1], indexing="ij")
    verts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, ground_z)])
    idx = np.arange((cells + 1) ** 2).reshape(cells + 1, cells + 1)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], axis=-1).reshape(-1, 4)
    mesh = bpy.data.meshes.new("Ground")
    mesh.from_pydata(verts.tolist(), [], quads.tolist())
    mesh.materials.append(make_material("Ground", GROUND_COLOR))
    ground = bpy.data.objects.new("Ground", mesh)
    ground.color = GROUND_COLOR
    scene.collection.objects.link(ground)

    cam_data = bpy.data.cameras.new("Camera")
    cam_data.lens = lens
    cam_data.clip_start = 0.05 * unit
    cam_data.clip_end = 200.0 * unit
    cam = bpy.data.objects.new("Camera", cam_data)
    scene.collection.objects.link(cam)
    cam.location = Vector(center + cam_offset)
    look_at(cam, center)
    if follow is not None:
        target, bone, axes = follow
        con = cam.constraints.new("COPY_LOCATION")
        con.name = "Follow character"
        con.target = target
        con.subtarget = bone
        con.use_x, con.use_y, con.use_z = axes
        con.use_offset = True
        # With use_offset the bone's position is added: offset the camera from where the bone is now.
        head = np.array(target.matrix_world @ target.pose.bones[bone].head)
        cam.location = Vector(np.array(cam.location) - head * np.array(axes, float))
    scene.camera = cam

    sun_data = bpy.data.lights.new("Sun", "SUN")
    sun_data.energy = 3.0
    sun_data.angle = np.radians(5.0)
    sun = bpy.data.objects.new("Sun", sun_data)
    sun.location = Vector(center + np.array([2.0, -2.0, 5.0]) * unit)
    sun.rotation_euler = (np.radians(40.0), 0.0, np.radians(35.0))
    scene.collection.objects.link(sun)

    world = bpy.data.worlds.new("World")
    world.color = WORLD_COLOR
    scene.world = world

    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x, scene.render.resolution_y = 640, 480
    scene.render.resolution_percentage = 100
    shading = scene.display.shading
    shading.light = "STUDIO"
    try:
        shading.studio_light = "basic.sl"  # lights the floor better than the default at grazing angles
    except TypeError:
        pass
    shading.color_type = "OBJECT"
    shading.show_shadows = True
    shading.shadow_intensity = 0.35
    shading.show_cavity = False
    scene.display.light_direction = (0.35, 0.45, 0.82)
    scene.view_settings.view_transform = "Standard"


# --------------------------------------------------------------------------------------------------------
# Building the samples
# --------------------------------------------------------------------------------------------------------

def build_authored(kind: str, author: Callable) -> dict:
    """A fresh scene with the meta-rig, the authored action ``kind``, the mannequin and the dressing."""
    reset()
    scene = bpy.context.scene
    arm = add_metarig()
    n = int(round(DURATION_S * FPS))
    frames = np.arange(1, n + 1, dtype=float)
    t = (frames - 1.0) / FPS
    rig = RestRig(arm)
    D, root_pos, report = author(rig, t)
    if not report["reached"].all():
        bad = np.flatnonzero(~report["reached"])
        raise RuntimeError(f"{kind}: IK target out of reach on frames {frames[bad][:10]}")
    # Feet never go through the floor (sole points >= 0 up to the round-off of the IK).
    for side in "LR":
        low = sole_points(rig, D, root_pos, side)[..., 2].min()
        if low < -1e-6:
            raise RuntimeError(f"{kind}: foot {side} goes {-low * 100:.1f} cm under the floor")
    set_scene_timing(scene, n)
    write_action(arm, kind, pose_channels(rig, arm, frames, D, root_pos), bones=list(KEYED),
                 assign=True)
    caps = metarig_capsules(rig)
    build_mannequin(arm, caps, nose=("spine.006", np.array([0.0, -0.125, 1.845]), 0.022))
    scene.frame_set(1)
    if kind == "walk":
        dress_scene(scene, 1.0, 0.0, np.array([0.0, 0.0, 0.95]), np.array([3.6, -3.4, 1.5]),
                    follow=(arm, "spine", (False, True, False)), lens=40.0)
    else:
        # From the front-right: the bladed stance (left foot forward) and both hands read clearly.
        dress_scene(scene, 1.0, 0.0, np.array([0.0, -0.05, 0.95]), np.array([-2.3, -3.95, 1.2]),
                    follow=None, lens=45.0)
    scene.frame_set(1)
    set_character_height(arm)
    return report


def set_character_height(arm) -> None:
    """The meta-rig is modelled in metres: record its own standing height, so that 1 unit = 1 m."""
    import anticipation_addon
    from anticipation_addon.adapters.armature import skeleton_from_armature
    from anticipation_addon.core.mapping import auto_map
    from anticipation_addon.core.rig import rest_height

    if not hasattr(bpy.types.Object, "anticipation_rig"):
        anticipation_addon.register()
    skel = skeleton_from_armature(arm)
    arm.anticipation_rig.character_height = round(rest_height(skel, auto_map(skel)), 3)


def build_from_bvh(path: Path) -> None:
    """Import a user's BVH with Blender's importer and bind a capsule mannequin to it."""
    reset()
    scene = bpy.context.scene
    bpy.ops.import_anim.bvh(filepath=str(path), update_scene_fps=True, update_scene_duration=True)
    arm = bpy.context.object
    if arm is None or arm.type != "ARMATURE":
        raise RuntimeError(f"{path}: the BVH importer made no armature")
    bones = arm.data.bones
    rest = np.array([tuple(b.head_local) for b in bones] + [tuple(b.tail_local) for b in bones])
    mw = np.array(arm.matrix_world)
    world_rest = rest @ mw[:3, :3].T + mw[:3, 3]
    height = float(world_rest[:, 2].max() - world_rest[:, 2].min())
    unit = height / 1.75  # scene units per metre, taking the character as 1.75 m tall
    caps = generic_capsules(arm, height)
    build_mannequin(arm, caps)
    # Ground under the lowest bone point seen over the clip, minus the foot capsule.
    lowest = np.inf
    start, end = scene.frame_start, scene.frame_end
    for f in np.unique(np.linspace(start, end, 40).round().astype(int)):
        scene.frame_set(int(f))
        m = np.array(arm.matrix_world)
        pts = np.array([tuple(pb.head) for pb in arm.pose.bones] + [tuple(pb.tail) for pb in arm.pose.bones])
        lowest = min(lowest, float((pts @ m[:3, :3].T + m[:3, 3])[:, 2].min()))
    scene.frame_set(start)
    root = next(b for b in arm.data.bones if b.parent is None)
    root_head = np.array(arm.matrix_world @ arm.pose.bones[root.name].head)
    center = np.array([root_head[0], root_head[1], lowest + 0.55 * height])
    dress_scene(scene, unit, lowest - 0.02 * height, center, np.array([2.6, -3.9, 0.65]) * unit,
                follow=(arm, root.name, (True, True, False)), lens=40.0)


def save(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    bpy.context.preferences.filepaths.save_version = 0  # no .blend1 backup next to the sample
    bpy.ops.wm.save_as_mainfile(filepath=str(path), compress=True, check_existing=False)
    print(f"make_samples: wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")


def compat_python() -> Path | None:
    """The 4.2 LTS venv's interpreter, if the project has one (see the Makefile)."""
    for rel in (".venv42/bin/python", ".venv42/Scripts/python.exe"):
        if (ROOT / rel).exists():
            return ROOT / rel
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--bvh", type=Path, help="build a sample from this BVH file instead")
    parser.add_argument("-o", "--output", type=Path,
                        help="output .blend (with --bvh) or output folder (default: sample_blends/)")
    parser.add_argument("--only", choices=("guard", "walk"), help="build only this authored sample")
    parser.add_argument("--here", action="store_true",
                        help="save with this Blender even if it is newer than 4.2 (see below)")
    args = parser.parse_args(argv)
    if args.bvh is not None:
        if not args.bvh.is_file():
            parser.error(f"no BVH file at {args.bvh}")
        out = args.output or Path(args.bvh.stem + ".blend")
        build_from_bvh(args.bvh)
        save(out)
        return 0
    if bpy.app.version >= (5, 0, 0) and not args.here:
        # Blender 5.0 saves .blend files that 4.2 LTS cannot read; the committed samples must open in
        # every supported version (4.2 to 5.0), so they are saved by the oldest one when it is installed.
        other = compat_python()
        if other is not None:
            print(f"make_samples: saving with Blender 4.2 LTS ({other}) so 4.2 to 5.0 all open the samples")
            return subprocess.call([str(other), str(Path(__file__).resolve()), "--here", *argv])
        print("make_samples: WARNING: no .venv42; files saved by Blender 5.0 do not open in 4.2 LTS")
    out_dir = args.output or HERE
    for kind, author in (("guard", author_guard), ("walk", author_walk)):
        if args.only and args.only != kind:
            continue
        build_authored(kind, author)
        save(out_dir / f"{kind}.blend")
    return 0


if __name__ == "__main__":
    status = main()
    # bpy 4.2 as a Python module crashes (SIGSEGV) in the interpreter's teardown once Rigify has been
    # imported, after all the work is done and saved: leave without the teardown.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)
