"""Automatic role mapping (Section III-B, Fig. 3) on the real clips, the Rigify meta-rig and a Mixamo rig.

The expected maps below are the ground truth, written by hand per naming convention from each
convention's documentation and the clips' hierarchies (see ../shared/mocap/README.md), not read back
from the code.
"""

from __future__ import annotations

import dataclasses
import io
from contextlib import redirect_stdout

import numpy as np
import pytest
from conftest import CLIPS, import_clip, reset_blender

from anticipation_addon.core.mapping import MappingError, auto_map, check_map, missing_roles, side_of
from anticipation_addon.core.roles import REQUIRED, ROLES
from anticipation_addon.core.skeleton import Skeleton


def _sided(left: dict[str, list[str]], swap: tuple[str, str]) -> dict[str, list[str]]:
    """``left`` (roles ending in _l) plus the same roles on the right, bone names with ``swap`` applied."""
    out = dict(left)
    for role, bones in left.items():
        if role.endswith("_l"):
            out[role[:-2] + "_r"] = [b.replace(*swap) for b in bones]
    return out


#: MotionBuilder-style CMU: LeftShoulder is the clavicle; LowerBack is the waist; Spine1 (zero length,
#: where the arms and neck branch) is an extra back bone, Neck1 an extra neck bone.  LHipJoint (offset
#: from the hips to the hip joint) and the finger bones are not mapped.
MB_CMU = _sided({
    "pelvis": ["Hips"], "waist": ["LowerBack"], "back": ["Spine", "Spine1"], "neck": ["Neck", "Neck1"],
    "head": ["Head"],
    "clavicle_l": ["LeftShoulder"], "shoulder_l": ["LeftArm"], "elbow_l": ["LeftForeArm"],
    "wrist_l": ["LeftHand"],
    "hip_l": ["LeftUpLeg"], "knee_l": ["LeftLeg"], "ankle_l": ["LeftFoot"], "toe_l": ["LeftToeBase"],
}, ("Left", "Right"))

#: cgspeed 3dsMax-style CMU: LeftCollar is the clavicle and LeftShoulder the UPPER ARM (arms point
#: down in the rest pose); lowerneck + Neck make the neck; lhand/LFingers/LThumb are hand bones.
MAX_CMU = _sided({
    "pelvis": ["Hips"], "waist": ["lowerback"], "back": ["Chest", "Chest2"], "neck": ["lowerneck", "Neck"],
    "head": ["Head"],
    "clavicle_l": ["LeftCollar"], "shoulder_l": ["LeftShoulder"], "elbow_l": ["LeftElbow"],
    "wrist_l": ["LeftWrist"],
    "hip_l": ["LeftHip"], "knee_l": ["LeftKnee"], "ankle_l": ["LeftAnkle"], "toe_l": ["LeftToe"],
}, ("Left", "Right"))

#: Reallusion CC_Base (100 joints): CC_Base_Pelvis (the legs' offset bone), twist, share, finger,
#: toe, breast and face bones are not mapped.
CC_BASE = _sided({
    "pelvis": ["CC_Base_Hip"], "waist": ["CC_Base_Waist"], "back": ["CC_Base_Spine01", "CC_Base_Spine02"],
    "neck": ["CC_Base_NeckTwist01", "CC_Base_NeckTwist02"], "head": ["CC_Base_Head"],
    "clavicle_l": ["CC_Base_L_Clavicle"], "shoulder_l": ["CC_Base_L_Upperarm"],
    "elbow_l": ["CC_Base_L_Forearm"], "wrist_l": ["CC_Base_L_Hand"],
    "hip_l": ["CC_Base_L_Thigh"], "knee_l": ["CC_Base_L_Calf"], "ankle_l": ["CC_Base_L_Foot"],
    "toe_l": ["CC_Base_L_ToeBase"],
}, ("_L_", "_R_"))

#: Eyes, JAPAN (yokoyama clips): a single Chest bone (the back, no waist), no toe bones.
EYES = _sided({
    "pelvis": ["Hips"], "back": ["Chest"], "neck": ["Neck"], "head": ["Head"],
    "clavicle_l": ["LeftCollar"], "shoulder_l": ["LeftUpArm"], "elbow_l": ["LeftLowArm"],
    "wrist_l": ["LeftHand"],
    "hip_l": ["LeftUpLeg"], "knee_l": ["LeftLowLeg"], "ankle_l": ["LeftFoot"],
}, ("Left", "Right"))

#: Eyes, JAPAN in 3dsMax naming (takiguchi): Chest is the waist (just above the hips), Chest2 the back,
#: LeftShoulder the upper arm, no toe bones.
EYES_MAX = _sided({
    "pelvis": ["Hips"], "waist": ["Chest"], "back": ["Chest2"], "neck": ["Neck"], "head": ["Head"],
    "clavicle_l": ["LeftCollar"], "shoulder_l": ["LeftShoulder"], "elbow_l": ["LeftElbow"],
    "wrist_l": ["LeftWrist"],
    "hip_l": ["LeftHip"], "knee_l": ["LeftKnee"], "ankle_l": ["LeftAnkle"],
}, ("Left", "Right"))

EXPECTED = {"mb_cmu": MB_CMU, "max_cmu": MAX_CMU, "cc_base": CC_BASE, "eyes": EYES, "eyes_max": EYES_MAX}

#: Rigify human meta-rig: spine.004/.005 are the neck, spine.006 the head (its face bones are not
#: mapped), shoulder.L the clavicle; pelvis.L/R, breast and heel.02 bones are not mapped.
METARIG = _sided({
    "pelvis": ["spine"], "waist": ["spine.001"], "back": ["spine.002", "spine.003"],
    "neck": ["spine.004", "spine.005"], "head": ["spine.006"],
    "clavicle_l": ["shoulder.L"], "shoulder_l": ["upper_arm.L"], "elbow_l": ["forearm.L"],
    "wrist_l": ["hand.L"],
    "hip_l": ["thigh.L"], "knee_l": ["shin.L"], "ankle_l": ["foot.L"], "toe_l": ["toe.L"],
}, (".L", ".R"))

#: Mixamo: LeftShoulder is the clavicle (as in MotionBuilder), HeadTop_End / LeftToe_End / finger bones
#: are not mapped.
MIXAMO = _sided({
    "pelvis": ["mixamorig:Hips"], "waist": ["mixamorig:Spine"],
    "back": ["mixamorig:Spine1", "mixamorig:Spine2"], "neck": ["mixamorig:Neck"], "head": ["mixamorig:Head"],
    "clavicle_l": ["mixamorig:LeftShoulder"], "shoulder_l": ["mixamorig:LeftArm"],
    "elbow_l": ["mixamorig:LeftForeArm"], "wrist_l": ["mixamorig:LeftHand"],
    "hip_l": ["mixamorig:LeftUpLeg"], "knee_l": ["mixamorig:LeftLeg"], "ankle_l": ["mixamorig:LeftFoot"],
    "toe_l": ["mixamorig:LeftToeBase"],
}, ("Left", "Right"))


# ----------------------------------------------------------------------------------------- helpers

_SKELETONS: dict[str, Skeleton] = {}


def clip_skeleton(name: str) -> Skeleton:
    """The rest skeleton of a real clip imported by Blender's BVH importer (imported once per run)."""
    if name not in _SKELETONS:
        from anticipation_addon.adapters.armature import skeleton_from_armature

        with redirect_stdout(io.StringIO()):  # the importer prints a line per zero-length bone
            obj = import_clip(name)
        _SKELETONS[name] = skeleton_from_armature(obj)
    return _SKELETONS[name]


def metarig_skeleton() -> Skeleton:
    """Blender's bundled Rigify human meta-rig (Rigify enabled the way a user does)."""
    import bpy

    from anticipation_addon.adapters.armature import skeleton_from_armature

    reset_blender()
    with redirect_stdout(io.StringIO()):
        bpy.ops.preferences.addon_enable(module="rigify")
        bpy.ops.object.armature_human_metarig_add()
    return skeleton_from_armature(bpy.context.object)


def build_armature(name: str, bones: list[tuple[str, str | None, tuple, tuple]], *,
                   rotation=(0.0, 0.0, 0.0), scale=(1.0, 1.0, 1.0)) -> Skeleton:
    """A new armature object from (bone, parent, head, tail) in armature space, read back as a Skeleton."""
    import bpy

    from anticipation_addon.adapters.armature import skeleton_from_armature

    reset_blender()
    arm = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, arm)
    bpy.context.scene.collection.objects.link(obj)
    obj.rotation_euler = rotation
    obj.scale = scale
    bpy.context.view_layer.objects.active = obj
    obj.select_set(True)
    bpy.ops.object.mode_set(mode="EDIT")
    for bone, parent, head, tail in bones:
        eb = arm.edit_bones.new(bone)
        eb.head, eb.tail = head, tail
        if parent is not None:
            eb.parent = arm.edit_bones[parent]
    bpy.ops.object.mode_set(mode="OBJECT")
    bpy.context.view_layer.update()
    return skeleton_from_armature(obj)


Row = tuple[str, str | None, tuple]


def _chain(spec: list[Row], end: float = 0.5) -> list[tuple[str, str | None, tuple, tuple]]:
    """(bone, parent, head) rows -> (bone, parent, head, tail): tail at the first child's head, or for a
    leaf ``end`` x its parent bone's direction (as importers give leaf bones a length)."""
    heads = {b: np.asarray(h, float) for b, _, h in spec}
    first_child: dict[str, str] = {}
    for b, p, _ in spec:
        if p is not None:
            first_child.setdefault(p, b)
    out = []
    for b, p, _ in spec:
        h = heads[b]
        if b in first_child:
            t = heads[first_child[b]]
        else:
            d = h - heads[p] if p is not None else np.array([0.0, 0.0, 1.0])
            t = h + end * d
        if np.linalg.norm(t - h) < 1e-6:
            t = h + np.array([0.0, 0.0, 0.1])
        out.append((b, p, tuple(h), tuple(t)))
    return out


def mixamo_spec() -> list[tuple[str, str | None, tuple]]:
    """Mixamo's skeleton (hierarchy and names as Mixamo exports them), in a plausible T-pose in cm,
    Y up and facing +Z, the character's left at +X: the way a Mixamo FBX arrives in Blender, inside an
    armature object rotated 90 deg about X with scale 0.01.  No Mixamo file is available to the project,
    so the positions are our own estimate of a 1.8 m character, not Mixamo's data."""
    p = "mixamorig:"
    rows: list[tuple[str, str | None, tuple]] = [
        (p + "Hips", None, (0, 104, 0)),
        (p + "Spine", p + "Hips", (0, 114, 1.5)),
        (p + "Spine1", p + "Spine", (0, 126, 2)),
        (p + "Spine2", p + "Spine1", (0, 139, 1.5)),
        (p + "Neck", p + "Spine2", (0, 153, -0.5)),
        (p + "Head", p + "Neck", (0, 163, 1)),
        (p + "HeadTop_End", p + "Head", (0, 182, 2)),
    ]
    for side, s in (("Left", 1.0), ("Right", -1.0)):
        rows += [
            (p + side + "Shoulder", p + "Spine2", (6 * s, 148, 0)),
            (p + side + "Arm", p + side + "Shoulder", (18 * s, 147, -1.5)),
            (p + side + "ForeArm", p + side + "Arm", (45 * s, 147, -2.5)),
            (p + side + "Hand", p + side + "ForeArm", (71 * s, 147, -1)),
        ]
        fingers = {"Thumb": [(74, 145, 3), (77, 144, 6), (79.5, 143.5, 8), (82, 143, 9.5)],
                   "Index": [(80, 147.5, 2.5), (84, 147.5, 2.7), (86.5, 147.5, 2.8), (88.5, 147.5, 2.9)],
                   "Middle": [(80.5, 147.5, 0.3), (85, 147.5, 0.3), (88, 147.5, 0.3), (90, 147.5, 0.3)],
                   "Ring": [(80, 147.3, -1.8), (84.3, 147.3, -1.8), (87, 147.3, -1.8), (89, 147.3, -1.8)],
                   "Pinky": [(79, 147, -3.8), (82.5, 147, -3.8), (84.5, 147, -3.8), (86.5, 147, -3.8)]}
        for finger, pts in fingers.items():
            parent = p + side + "Hand"
            for k, (x, y, z) in enumerate(pts, start=1):
                bone = f"{p}{side}Hand{finger}{k}"
                rows.append((bone, parent, (x * s, y, z)))
                parent = bone
        rows += [
            (p + side + "UpLeg", p + "Hips", (9 * s, 95, 0)),
            (p + side + "Leg", p + side + "UpLeg", (9.5 * s, 53, 0.5)),
            (p + side + "Foot", p + side + "Leg", (10 * s, 9, -2.5)),
            (p + side + "ToeBase", p + side + "Foot", (10 * s, 1.5, 11)),
            (p + side + "Toe_End", p + side + "ToeBase", (10 * s, 1.5, 19)),
        ]
    return rows


def renamed(skel: Skeleton, names: list[str]) -> Skeleton:
    return dataclasses.replace(skel, names=list(names))


def mirrored(skel: Skeleton) -> Skeleton:
    """The skeleton reflected through the YZ plane (x -> -x), names unchanged."""
    s = np.diag([-1.0, 1.0, 1.0, 1.0])
    rest = s @ skel.rest @ s
    tails = skel.tails * np.array([-1.0, 1.0, 1.0])
    return dataclasses.replace(skel, rest=rest, tails=tails)


def in_names(skel: Skeleton, other: Skeleton, role_map: dict[str, list[str]]) -> dict[str, list[str]]:
    """``role_map`` of ``other`` written with the bone names of ``skel`` (same bones, same order)."""
    return {r: [skel.names[other.index(b)] for b in bones] for r, bones in role_map.items()}


def assert_map(got: dict[str, list[str]], expected: dict[str, list[str]]) -> None:
    """Role by role, with the roles a rig lacks absent from both."""
    for role in ROLES:
        assert got.get(role) == expected.get(role), f"{role}: {got.get(role)} != {expected.get(role)}"
    assert set(got) <= set(ROLES)


# ---------------------------------------------------------------------------------------- real data


def test_auto_map_real_clip(clip_name):
    """Each convention's automatic map is right role by role, with no user input."""
    skel = clip_skeleton(clip_name)
    got = auto_map(skel)
    assert_map(got, EXPECTED[CLIPS[clip_name]["convention"]])
    check_map(skel, got)
    assert missing_roles(skel, got) == []


def test_auto_map_uses_hierarchy_and_geometry_not_names(clip_name):
    """With every bone renamed b000, b001, ... the map finds the same bones, sides included: the
    hierarchy and rest geometry alone decide (LeftShoulder is a clavicle in one clip, an arm in another)."""
    skel = clip_skeleton(clip_name)
    anon = renamed(skel, [f"b{i:03d}" for i in range(len(skel))])
    assert_map(in_names(skel, anon, auto_map(anon)), EXPECTED[CLIPS[clip_name]["convention"]])


def test_mirrored_names_lose_to_two_geometric_signals():
    """MotionBuilder clip reflected x -> -x with its names kept: the feet still point to -Y, so the
    bones named Left are on the character's right by both the foot direction and the +X convention;
    two clear geometric signals outvote the names."""
    skel = mirrored(clip_skeleton("cmu_02_01_walk"))
    got = auto_map(skel)
    assert got["hip_l"] == ["RightUpLeg"] and got["wrist_l"] == ["RightHand"]
    assert got["clavicle_r"] == ["LeftShoulder"] and got["toe_r"] == ["LeftToeBase"]


def test_names_win_against_one_geometric_signal():
    """CC_Base clip reflected x -> -x: its rest feet point up (no clear foot direction), so only the +X
    convention contradicts the names, and the names decide."""
    skel = mirrored(clip_skeleton("cmu_02_05_punch_strike_ccbase_60fps"))
    assert_map(auto_map(skel), CC_BASE)


def test_auto_map_rigify_metarig():
    """Blender's own human meta-rig (face bones, pelvis.L/R, breasts, heels) maps as Rigify means it."""
    skel = metarig_skeleton()
    assert_map(auto_map(skel), METARIG)
    anon = renamed(skel, [f"b{i:03d}" for i in range(len(skel))])
    assert_map(in_names(skel, anon, auto_map(anon)), METARIG)


def test_auto_map_mixamo():
    """Mixamo names (LeftShoulder = clavicle, HeadTop_End, LeftToe_End, 4-bone fingers) on an armature
    rotated 90 deg about X with scale 0.01, as an FBX import leaves it."""
    skel = build_armature("mixamo", _chain(mixamo_spec()), rotation=(np.pi / 2, 0.0, 0.0),
                          scale=(0.01, 0.01, 0.01))
    assert skel.object_matrix[2, 1] > 0.009  # armature Y is world up
    assert_map(auto_map(skel), MIXAMO)


def test_auto_map_survives_object_rotation_and_nonuniform_scale():
    """The same Mixamo rig turned 130 deg about Z and scaled (2, 0.5, 1) maps the same way."""
    import bpy

    spec = _chain(mixamo_spec())
    skel = build_armature("mixamo", spec, rotation=(np.pi / 2, 0.0, np.radians(130)), scale=(2.0, 0.5, 1.0))
    bpy.context.object.location = (3.0, -4.0, 1.0)
    assert_map(auto_map(skel), MIXAMO)


# ------------------------------------------------------------------------------------- non-humanoids


def test_tail_chain_is_not_a_humanoid():
    """A single chain of five bones: every required role is reported missing."""
    spec = [("tail.000", None, (0, 0, 1.0))]
    spec += [(f"tail.{k:03d}", f"tail.{k - 1:03d}", (0, 0.2 * k, 1.0)) for k in range(1, 5)]
    skel = build_armature("tail", _chain(spec))
    assert len(skel) == 5
    with pytest.raises(MappingError) as err:
        auto_map(skel)
    assert err.value.missing == list(REQUIRED)
    assert "shoulder_l" in str(err.value) and "pelvis" in str(err.value)


def test_quadruped_front_legs_are_not_arms():
    """Four legs, a horizontal spine, a neck, a head and a tail (metres, facing -Y): the front legs hang
    across the trunk like the hind legs, so the arm roles are missing."""
    spec = [
        ("hips", None, (0, 0.5, 1.0)), ("spine", "hips", (0, 0.2, 1.0)), ("chest", "spine", (0, -0.2, 1.0)),
        ("neck", "chest", (0, -0.5, 1.05)), ("head", "neck", (0, -0.75, 1.35)),
    ]
    for s, x in (("L", 0.15), ("R", -0.15)):
        spec += [
            (f"thigh.{s}", "hips", (x, 0.5, 0.95)), (f"shin.{s}", f"thigh.{s}", (x, 0.45, 0.55)),
            (f"hind_paw.{s}", f"shin.{s}", (x, 0.55, 0.1)),
            (f"front_upper.{s}", "chest", (x, -0.4, 0.95)),
            (f"front_lower.{s}", f"front_upper.{s}", (x, -0.4, 0.55)),
            (f"front_paw.{s}", f"front_lower.{s}", (x, -0.45, 0.1)),
        ]
    spec += [(f"tail.{k}", "hips" if k == 1 else f"tail.{k - 1}", (0, 0.5 + 0.15 * k, 1.0 - 0.02 * k))
             for k in range(1, 6)]
    skel = build_armature("dog", _chain(spec))
    with pytest.raises(MappingError) as err:
        auto_map(skel)
    assert err.value.missing == ["shoulder_l", "elbow_l", "wrist_l", "shoulder_r", "elbow_r", "wrist_r"]
    assert "shoulder_l" in str(err.value)


# ---------------------------------------------------------------------------------- check_map & co.


def test_check_map_catches_user_mistakes():
    """Edits a user could make in the panel: each is refused with a message naming the problem."""
    skel = clip_skeleton("cmu_131_01_start_walk_stop_3dsmax")
    good = auto_map(skel)

    twice = {**good, "shoulder_l": ["LeftCollar"]}  # also the clavicle
    with pytest.raises(MappingError, match="LeftCollar"):
        check_map(skel, twice)

    unknown = {**good, "elbow_l": ["LeftForearm"]}  # not a bone of this rig (MotionBuilder-ish spelling)
    with pytest.raises(MappingError, match="LeftForearm") as err:
        check_map(skel, unknown)
    assert err.value.missing == ["elbow_l"]
    assert missing_roles(skel, unknown) == ["elbow_l"]

    no_head = {r: b for r, b in good.items() if r != "head"}
    with pytest.raises(MappingError) as err:
        check_map(skel, no_head)
    assert err.value.missing == ["head"]

    not_chain = {**good, "back": ["Chest2", "Chest"]}  # extra before its parent
    with pytest.raises(MappingError, match="parent-child"):
        check_map(skel, not_chain)

    swapped = {**good, "hip_l": ["LeftKnee"], "knee_l": ["LeftHip"]}
    with pytest.raises(MappingError, match="knee_l"):
        check_map(skel, swapped)

    crossed = {**good, "knee_l": ["RightKnee"], "knee_r": ["LeftKnee"]}
    with pytest.raises(MappingError):
        check_map(skel, crossed)


def test_missing_roles_ignores_absent_optional_roles():
    """Eyes, JAPAN rigs have no waist and no toes: fine.  Without wrists, both are named."""
    skel = clip_skeleton("eyesjapan_fighting-31-syotei-yokoyama")
    good = auto_map(skel)
    assert "waist" not in good and "toe_l" not in good
    assert missing_roles(skel, good) == []
    no_wrists = {r: b for r, b in good.items() if not r.startswith("wrist")}
    assert missing_roles(skel, no_wrists) == ["wrist_l", "wrist_r"]


@pytest.mark.parametrize("name, side", [
    # MotionBuilder / Mixamo / 3dsMax / Eyes, JAPAN
    ("LeftShoulder", "l"), ("RightUpLeg", "r"), ("mixamorig:LeftHandIndex1", "l"),
    ("mixamorig:RightToe_End", "r"), ("LeftCollar", "l"), ("RightLowArm", "r"),
    ("LHipJoint", "l"), ("RHipJoint", "r"), ("LThumb", "l"), ("lhand", "l"), ("rhand", "r"),
    ("RFingers", "r"),
    # Reallusion CC_Base
    ("CC_Base_L_Thigh", "l"), ("CC_Base_R_Forearm", "r"), ("CC_Base_L_RibsTwist", "l"),
    # Rigify / Blender
    ("thigh.L", "l"), ("f_index.01.R", "r"), ("heel.02.L", "l"), ("upper_arm.R.001", "r"),
    # Unreal, Poser/DAZ, Biped
    ("upperarm_l", "l"), ("calf_r", "r"), ("lShldr", "l"), ("rThigh", "r"), ("Bip01 L Thigh", "l"),
    ("L_Hand", "l"), ("Arm_Right", "r"),
    # no side
    ("Hips", None), ("lowerback", None), ("LowerBack", None), ("lowerneck", None), ("Spine1", None),
    ("CC_Base_Hip", None), ("spine.006", None), ("Head", None), ("Root", None), ("Ribs", None),
    ("mixamorig:HeadTop_End", None), ("CC_Base_R_Eye_L", None),
])
def test_side_of(name, side):
    assert side_of(name) == side


def test_a_skeleton_mapped_again_gets_a_fresh_map_and_an_edited_one_a_new_map():
    """:func:`auto_map` keeps its recent results by the skeleton's contents: a skeleton equal in every
    field (another read of the same armature) gets the same map as a copy the caller may change, and a
    skeleton whose rest pose or names changed, even in place, is mapped afresh."""
    skel = clip_skeleton("cmu_02_01_walk")
    first = auto_map(skel)
    first["hip_l"].append("not a bone")
    first["pelvis"] = []
    assert_map(auto_map(dataclasses.replace(skel)), MB_CMU)    # an equal skeleton, another object
    edited = dataclasses.replace(skel, rest=skel.rest.copy(), tails=skel.tails.copy())
    assert_map(auto_map(edited), MB_CMU)
    flip = mirrored(skel)
    edited.rest[:] = flip.rest        # reflected in place: the same object, other contents
    edited.tails[:] = flip.tails
    got = auto_map(edited)
    assert got["hip_l"] == ["RightUpLeg"] and got["wrist_l"] == ["RightHand"]
    anon = renamed(skel, [f"b{i:03d}" for i in range(len(skel))])
    assert_map(in_names(skel, anon, auto_map(anon)), MB_CMU)
    assert_map(auto_map(skel), MB_CMU)
