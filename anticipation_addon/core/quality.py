"""Motion quality of a baked anticipation, measured against the capture it came from, with its bounds.

The measures use their own body model, built here from the armature's rest pose alone (:func:`body_map`),
so that a mistake of the synthesis's role map or body model cannot hide in its own check:

* **bone speed** -- each bone's angular speed (deg/s) is the angle of the frame-to-frame change of its
  rotation *relative to its parent* (pose-space matrices, ``parent^-1 @ bone``; the root bone's own pose
  space), times the frame rate.  Bound over [recognize, return]: ``max(1.5 x the capture's fastest bone
  in that window, 1000 deg/s)`` (the synthesis of Section V-B must not whip);
* **seams** -- at each key (recognize and return, the window's ends; startle; sustain) the jump in
  velocity of every bone head (m/s, the second difference times the frame rate) and of every bone's
  angular velocity (deg/s), at the key and the frames either side of it, each bone against twice the
  larger of its own jumps in the result at the neighbouring frames (3 to 6 frames away) and its jump in
  the capture at the key, plus a floor (:data:`SEAM_FLOOR_M_S`, :data:`SEAM_FLOOR_DEG_S`); and the
  pelvis's peak speed against ``1.25 x the capture's + 0.5 m/s``;
* **feet** (Section III-B) -- each foot's lowest contact point above the floor (the capture's own floor
  under that foot: where the capture's foot rests, :func:`foot_floors`) at the sustain key and at the
  impact, within 1 cm; on the frames where the capture has that foot planted, how far the result's foot
  rises above the capture's and slides (horizontally, relative to the capture's own foot) from where it
  was when the plant began, each within 1 cm; each foot's peak speed in the return (after the hold)
  against 1.25x the capture's fastest foot in the window;
* **balance** (Section IV) -- the signed distance of the whole-body COM's ground projection to the support
  polygon (the convex hull of the contact points of the feet on the floor; positive inside) at the
  sustain key and the impact, with two segment tables, de Leva (1996, the project's :mod:`.body` table)
  and Dempster (1955) as tabulated by Winter (:data:`DEMPSTER`): never worse than the capture's margin at
  that frame unless inside the polygon;
* **first contact** (Section III-A) -- the ball's keyed path swept between frames (:data:`SUBSTEPS` samples
  a frame, body and ball interpolated linearly) against capsules round the body's segments
  (:data:`CAPSULE_RADII`): the first segment the ball touches, and when.  For a head threat the arm should
  be first (the block);
* **return** (Section V-B) -- from the end of the hold to the return, the mean over bones of the angle
  between the result's and the capture's parent-relative rotation must fall monotonically (a growth above
  :data:`RETURN_GROWTH_TOL_DEG` a frame is flagged).

Lengths are in the rig's units and converted with ``metres_per_unit`` (the character's height over the
rig's height in units, :func:`stature_units`), never 1 unit = 1 m.  Mocap feet have no heel joint and mostly
end at the ball: each foot gets a heel point carried by its foot bone and a toe tip carried by its toe
bone (:func:`heel_offsets`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from .body import DE_LEVA, TRUNK_LENGTHS


class QualityError(ValueError):
    """The motion cannot be measured (the rig has no recognisable body); the message says why."""


# ---------------------------------------------------------------------------------------------------
# Bounds (where a user notices) and the measures' own constants
# ---------------------------------------------------------------------------------------------------

#: Bone speed bound: max(BONE_SPEED_FACTOR x the capture's fastest bone in the window, BONE_SPEED_MIN).
BONE_SPEED_FACTOR = 1.5
BONE_SPEED_MIN_DEG_S = 1000.0
#: Pelvis speed bound: PELVIS_FACTOR x the capture's pelvis peak + PELVIS_ADD_M_S.
PELVIS_FACTOR = 1.25
PELVIS_ADD_M_S = 0.5
#: Seams: a jump at a key may be SEAM_FACTOR x the larger of its neighbours' and the capture's, plus a floor.
SEAM_FACTOR = 2.0
SEAM_FLOOR_M_S = 0.5
SEAM_FLOOR_DEG_S = 200.0
#: Frames either side of a key that count as its neighbours (the key's own +-1 frames belong to the jump).
SEAM_NEIGHBOURS = (3, 4, 5, 6)
#: Feet: height at the keys, lift and slide of planted feet, all within FOOT_TOL_M.  At a key a foot is
#: on the floor within FOOT_TOL_M of it, or within FOOT_TOL_M of the capture's own foot where the capture
#: has that foot down (within PLANT_HEIGHT_M of the floor): the mocap's lowest point wanders 1-1.5 cm
#: between a resting foot and the same foot shuffling, which no one floor height reads within 1 cm.
FOOT_TOL_M = 0.01
#: Return foot speed bound: RETURN_FOOT_FACTOR x the capture's fastest foot in the window.
RETURN_FOOT_FACTOR = 1.25
#: A capture's foot is planted when its lowest point is within PLANT_HEIGHT_M of its floor and its
#: centre moves slower than PLANT_SPEED_M_S horizontally; a foot supports when within SUPPORT_HEIGHT_M.
PLANT_HEIGHT_M = 0.03
PLANT_SPEED_M_S = 0.4
SUPPORT_HEIGHT_M = 0.03
#: The floor under a foot is where the capture rests that foot around the frame measured: the
#: FLOOR_REST_PERCENTILE of its lowest point (a little under the median: the mocap's lowest point rides
#: 1-1.5 cm higher on some resting frames than on others) over the frames within FLOOR_WINDOW_S where it
#: rests (its centre slower than FLOOR_STILL_M_S for at least FLOOR_REST_S, and no more than
#: FLOOR_RAISED_M above the other foot: not a foot held up in a guard or a slow step), or over the
#: FLOOR_MIN_STILL such frames nearest in time; with fewer in the whole capture, the FLOOR_PERCENTILE of
#: its lowest point.  The captures' floors are not level planes: both feet stand 6-9 cm higher at one
#: end of CMU 131 or the Eyes, JAPAN sneak than at the other, 2-5 cm on the other clips, and a low
#: percentile over every frame reads the swing's dips; either would read the capture's own standing foot
#: as in the air.
FLOOR_STILL_M_S = 0.2
FLOOR_REST_S = 0.1
FLOOR_RAISED_M = 0.06
FLOOR_WINDOW_S = 0.3
FLOOR_MIN_STILL = 5
FLOOR_PERCENTILE = 5.0
FLOOR_REST_PERCENTILE = 35.0
#: Balance: a margin this much below the capture's (numerical noise) still counts as not worse.
MARGIN_TOL_M = 0.001
#: Return: growth of the mean joint-angle displacement per frame tolerated as noise.
RETURN_GROWTH_TOL_DEG = 0.1
#: Frames either side of the window that the measures read (the seams' neighbours and their differences).
READ_PAD = max(SEAM_NEIGHBOURS) + 2
#: Ball sweep: samples per frame interval.
SUBSTEPS = 32

#: Capsule radius of each segment as a fraction of stature (a body-model choice of this module, from
#: typical adult breadths: head 19 cm wide, chest 30 cm deep-ish, arm 9 cm, forearm 7 cm, hand 9 cm,
#: thigh 16 cm, shank 11 cm, foot 9 cm, for 1.75 m).
CAPSULE_RADII: dict[str, float] = {
    "head": 0.055, "neck": 0.03, "trunk": 0.085, "clavicle": 0.03, "upper_arm": 0.026, "forearm": 0.02,
    "hand": 0.025, "thigh": 0.045, "shank": 0.032, "foot": 0.025,
}
#: Segments that block: the ball reaching one of them first is a block.
ARM_PARTS: tuple[str, ...] = ("upper_arm", "forearm", "hand")

#: Dempster (1955) segment parameters as tabulated in D. A. Winter, "Biomechanics and Motor Control of
#: Human Movement" (Wiley), Table 4.1: segment -> (mass fraction of body mass, CM fraction of the
#: segment length from its proximal end).  End points: head and neck C7-T1 to ear canal (CM at the ear
#: canal); trunk greater trochanter to glenohumeral joint; upper arm glenohumeral to elbow axis; forearm
#: elbow axis to ulnar styloid; hand wrist axis to knuckle II of the middle finger; thigh greater
#: trochanter to femoral condyles; leg femoral condyles to medial malleolus; foot lateral malleolus to
#: head of metatarsal II.  The fractions add up to 1.000.
DEMPSTER: dict[str, tuple[float, float]] = {
    "head": (0.081, 1.000),
    "trunk": (0.497, 0.500),
    "upper_arm": (0.028, 0.436),
    "forearm": (0.016, 0.430),
    "hand": (0.006, 0.506),
    "thigh": (0.100, 0.433),
    "shank": (0.0465, 0.433),
    "foot": (0.0145, 0.500),
}
#: This body model's ear canal (the end of Dempster's head segment), as a fraction of C7 to vertex.
EAR_CANAL_FRACTION = 0.55
#: This body model's third metacarpale / knuckle (the hand segment's end), as a fraction of wrist to tip.
KNUCKLE_FRACTION = 0.55

SIDES: tuple[str, ...] = ("l", "r")


# ---------------------------------------------------------------------------------------------------
# Role lookup: the body from the rest pose's topology and geometry
# ---------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BodyMap:
    """Which points of a rig are the body's joints.

    Points are indexed into a ``(..., 2B, 3)`` array: the head of bone ``i`` is point ``i``, its tail point
    ``B + i``.  ``joints`` maps ``head_top``, ``cerv`` (the base of the neck), ``pelvis`` and per side
    ``shoulder``, ``elbow``, ``wrist``, ``hand_tip``, ``hip``, ``knee``, ``ankle``, ``toe`` to point indices;
    ``feet[side]`` are the points of the foot (the ankle and every bone below it) that can touch the floor.
    """

    names: tuple[str, ...]
    pelvis_bone: int
    joints: dict[str, int]
    feet: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_bones(self) -> int:
        return len(self.names)


def _path(parents: np.ndarray, i: int) -> list[int]:
    out = [i]
    while parents[out[-1]] >= 0:
        out.append(int(parents[out[-1]]))
    return out[::-1]


def _chain(parents: np.ndarray, leaf: int, branch: int, nb: int) -> list[tuple[int, int]]:
    """Joint-to-joint segments (point a, point b) from the bone after ``branch`` down to ``leaf``'s tail."""
    path = _path(parents, leaf)
    bones = path[path.index(branch) + 1:] if branch in path else path
    pts = [b for b in bones] + [nb + leaf]
    return list(zip(pts[:-1], pts[1:], strict=True))


def _two_longest(segs: list[tuple[int, int]], rest: np.ndarray) -> tuple[int, int]:
    """Indices of the upper and lower limb segments: the two consecutive segments longest together."""
    if len(segs) < 2:
        raise QualityError("a limb has fewer than two bones")
    lengths = np.array([float(np.linalg.norm(rest[b] - rest[a])) for a, b in segs])
    first = int(np.argmax(lengths[:-1] + lengths[1:]))
    return first, first + 1


def _subtree(parents: np.ndarray, root: int) -> list[int]:
    out, todo = [], [root]
    children: dict[int, list[int]] = {}
    for i, p in enumerate(parents):
        children.setdefault(int(p), []).append(i)
    while todo:
        b = todo.pop()
        out.append(b)
        todo.extend(children.get(b, []))
    return out


def _lca(parents: np.ndarray, a: int, b: int) -> int:
    pa, pb = _path(parents, a), _path(parents, b)
    common = -1
    for x, y in zip(pa, pb, strict=False):
        if x != y:
            break
        common = x
    return common


def _length(par: np.ndarray, pts: np.ndarray, nb: int, leaf: int, upto: int) -> float:
    """Joint-to-joint length of the chain from bone ``upto`` (excluded) down to ``leaf``'s tail."""
    return float(sum(np.linalg.norm(pts[b] - pts[a]) for a, b in _chain(par, leaf, upto, nb)))


def body_map(names: Sequence[str], parents: Sequence[int], pose: np.ndarray) -> BodyMap:
    """The body's joints on a rig, from one standing frame of its motion in world space (Z up).

    Args:
        names: bone names (B,).
        parents: parent index of each bone (-1 for a root).
        pose: (2B, 3) bone heads then tails on a frame where the character stands, world space.

    The feet are the lowest leaf of each leg; the arms the two leaves (off the legs) at the end of the
    longest chains from the pelvis that branch apart on the spine; the head top the highest point of
    the spine above that branch, off the arms.  In each leg the two consecutive joint-to-joint segments
    longest together are thigh and shank; in each arm the clavicle is the first segment when the chain
    has four or more, then upper arm and forearm.  Left is ``up x forward``, forward being where the
    toes point.  QualityError when the rig has no two legs and two arms.
    """
    par = np.asarray(parents, int)
    nb = len(par)
    pts = np.asarray(pose, float)
    if pts.shape != (2 * nb, 3) or nb < 8:
        raise QualityError(f"the rig has {nb} bones: too few for a body (two legs, two arms, trunk, head)")
    has_child = np.zeros(nb, bool)
    has_child[par[par >= 0]] = True
    leaves = [i for i in range(nb) if not has_child[i]]
    z = pts[:, 2]
    # Feet: the lowest leaf, then the lowest leaf outside its thigh.
    legs: list[tuple[int, list[tuple[int, int]], int, int]] = []
    for cand in sorted(leaves, key=lambda i: z[nb + i]):
        segs = _chain(par, cand, -1, nb)
        if len(segs) < 3:
            continue
        i_up, i_lo = _two_longest(segs, pts)
        if legs and legs[0][1][legs[0][2]][0] in _path(par, cand):
            continue   # another point of the first foot
        legs.append((cand, segs, i_up, i_lo))
        if len(legs) == 2:
            break
    if len(legs) < 2:
        raise QualityError("cannot find two legs on the rig (two chains ending at the lowest points)")
    leg_bones: set[int] = set()
    for _, segs, i_up, _ in legs:
        leg_bones.update(_subtree(par, segs[i_up][0]))
    pelvis_bone = _lca(par, legs[0][0], legs[1][0])
    if pelvis_bone < 0:
        raise QualityError("the rig's two legs do not hang off one pelvis")
    # Arms: the longest chains from the pelvis off the legs, branching apart on the spine.
    cands = sorted((i for i in leaves if i not in leg_bones),
                   key=lambda i: -_length(par, pts, nb, i, pelvis_bone))
    if len(cands) < 2:
        raise QualityError("cannot find two arms on the rig")
    a1 = cands[0]
    full = _length(par, pts, nb, a1, pelvis_bone)
    a2 = next((c for c in cands[1:] if _length(par, pts, nb, a1, _lca(par, a1, c)) >= 0.4 * full), None)
    if a2 is None:
        raise QualityError("cannot find two arms on the rig (no second arm off the spine)")
    branch = _lca(par, a1, a2)
    arms = []
    arm_bones: set[int] = set()
    for leaf in (a1, a2):
        segs = _chain(par, leaf, branch, nb)
        if len(segs) < 3:
            raise QualityError("an arm has fewer than three bones")
        i_up = 1 if len(segs) >= 4 else 0
        arms.append((leaf, segs, i_up, i_up + 1))
        arm_bones.update(_subtree(par, segs[0][0]))
    head_pts = [p for b in _subtree(par, branch) if b not in arm_bones for p in (b, nb + b)]
    top_pt = int(max(head_pts, key=lambda p: z[p]))
    # Sides: left is up x forward, forward where the toes point from the ankles.
    fwd = np.zeros(3)
    for _, segs, _, i_lo in legs:
        fwd += pts[segs[-1][1]] - pts[segs[i_lo][1]]
    fwd[2] = 0.0
    left = np.cross([0.0, 0.0, 1.0], fwd)
    joints: dict[str, int] = {"head_top": top_pt, "pelvis": pelvis_bone}
    feet: dict[str, np.ndarray] = {}
    leg_side = float((pts[legs[0][1][-1][1]] - pts[legs[1][1][-1][1]]) @ left) > 0
    for k, (_, segs, i_up, i_lo) in enumerate(legs):
        s = "l" if (k == 0) == leg_side else "r"
        joints[f"hip_{s}"], joints[f"knee_{s}"] = segs[i_up][0], segs[i_up][1]
        ankle = segs[i_lo][1]
        joints[f"ankle_{s}"], joints[f"toe_{s}"] = ankle, segs[-1][1]
        below = _subtree(par, ankle) if ankle < nb else []
        feet[s] = np.array(sorted({ankle, segs[-1][1]} | set(below) | {nb + b for b in below}), int)
    arm_side = float((pts[nb + arms[0][0]] - pts[nb + arms[1][0]]) @ left) > 0
    cerv = []
    for k, (leaf, segs, i_up, i_lo) in enumerate(arms):
        s = "l" if (k == 0) == arm_side else "r"
        joints[f"shoulder_{s}"], joints[f"elbow_{s}"] = segs[i_up][0], segs[i_up][1]
        joints[f"wrist_{s}"], joints[f"hand_tip_{s}"] = segs[i_lo][1], nb + leaf
        cerv.append(segs[0][0])
    joints["cerv_a"], joints["cerv_b"] = cerv
    need = [f"{j}_{s}" for j in ("hip", "knee", "ankle", "shoulder", "elbow", "wrist") for s in SIDES]
    if any(j not in joints for j in need):
        raise QualityError("cannot tell the rig's left from its right")
    return BodyMap(names=tuple(names), pelvis_bone=pelvis_bone, joints=joints, feet=feet)


def foot_bone(bm: BodyMap, side: str) -> int:
    """The bone carrying the foot: the one starting at the ankle (the shank when the ankle is a tip)."""
    a = bm.joints[f"ankle_{side}"]
    return a if a < bm.n_bones else a - bm.n_bones


def toe_bone(bm: BodyMap, side: str) -> int:
    """The bone whose tail is the foot's last point (the toe bone, or the foot bone on a rig without one)."""
    t = bm.joints[f"toe_{side}"]
    return t - bm.n_bones if t >= bm.n_bones else t


#: Ankle to the tip of the toes, horizontally, as a fraction of stature: three quarters of the foot's
#: length, 0.152 H (Drillis & Contini 1966, as tabulated by Winter, Fig. 4.1), the ankle standing about a
#: quarter of the foot from the heel.  Most mocap feet end at the ball (0.06-0.075 H ahead of the ankle
#: on the seven clips), some straight under the ankle: without a toe point a foot rolling onto its toes
#: would read as off the floor, and the support polygon would stop short of the toes.
TOE_REACH = 0.75 * 0.152


def heel_offsets(bm: BodyMap, pose: np.ndarray, world_mats: np.ndarray) -> np.ndarray:
    """(4, 3) each foot's heel in its foot bone's frame (left, then right), then its toe tip in its toe
    bone's frame (:func:`toe_bone`): the ankle dropped to the foot's lowest point, and the point at sole
    level :data:`TOE_REACH` ahead of the ankle (or the foot's last point, if further), on a standing frame
    (``pose`` (2B, 3) points, ``world_mats`` (B, 4, 4) the bones' world matrices), since mocap rigs have no
    heel joint and their feet mostly end at the ball."""
    out = np.empty((4, 3))
    h = stature_units(bm, pose)
    left = pose[bm.joints["hip_l"]] - pose[bm.joints["hip_r"]]
    facing = np.cross(left, [0.0, 0.0, 1.0])
    facing[2] = 0.0
    facing /= max(float(np.linalg.norm(facing)), 1e-300)
    for k, s in enumerate(SIDES):
        ankle = pose[bm.joints[f"ankle_{s}"]]
        sole = float(pose[bm.feet[s], 2].min())
        heel = ankle.copy()
        heel[2] = sole
        ahead = pose[bm.joints[f"toe_{s}"]] - ankle
        ahead[2] = 0.0
        reach = float(np.linalg.norm(ahead))
        fwd = ahead / reach if reach >= 0.02 * h else facing
        tip = ankle + fwd * max(TOE_REACH * h, reach)
        tip[2] = sole
        for row, bone, pt in ((k, foot_bone(bm, s), heel), (2 + k, toe_bone(bm, s), tip)):
            inv = np.linalg.inv(world_mats[bone])
            out[row] = inv[:3, :3] @ pt + inv[:3, 3]
    return out


def with_heels(bm: BodyMap) -> BodyMap:
    """``bm`` whose feet also have their heels and toe tips, the points after the bones' heads and tails:
    heels ``2B`` (left) and ``2B + 1`` (right), toe tips ``2B + 2`` and ``2B + 3``, as :func:`heel_points`
    gives them."""
    nb = bm.n_bones
    feet = {s: np.append(bm.feet[s], [2 * nb + k, 2 * nb + 2 + k]) for k, s in enumerate(SIDES)}
    return BodyMap(names=bm.names, pelvis_bone=bm.pelvis_bone, joints=dict(bm.joints), feet=feet)


def heel_points(bm: BodyMap, offsets: np.ndarray, world_mats: np.ndarray) -> np.ndarray:
    """(F, 4, 3) the heels carried by the foot bones' world matrices (F, B, 4, 4), then the toe tips by
    the toe bones' (:func:`heel_offsets`)."""
    bones = [foot_bone(bm, s) for s in SIDES] + [toe_bone(bm, s) for s in SIDES]
    m = world_mats[:, bones]
    return np.einsum("fkij,kj->fki", m[..., :3, :3], offsets) + m[..., :3, 3]


#: Thigh and shank lengths as fractions of stature (Drillis & Contini 1966, as tabulated by Winter,
#: Fig. 4.1): the hip joint to the ankle is 0.245 + 0.246 of the height.
LEG_FRACTION = 0.245 + 0.246


def stature_units(bm: BodyMap, pose: np.ndarray) -> float:
    """The character's standing height in the rig's units: both legs' mean hip-knee-ankle length over
    :data:`LEG_FRACTION` (mocap head tips are often short of the vertex, the legs' joints are not)."""
    legs = [np.linalg.norm(pose[bm.joints[f"hip_{s}"]] - pose[bm.joints[f"knee_{s}"]])
            + np.linalg.norm(pose[bm.joints[f"knee_{s}"]] - pose[bm.joints[f"ankle_{s}"]]) for s in SIDES]
    h = float(np.mean(legs)) / LEG_FRACTION
    if not h > 0:
        raise QualityError("the rig's legs have no length")
    return h


def body_points(bm: BodyMap, points: np.ndarray) -> dict[str, np.ndarray]:
    """(F, 3) positions of the body's joints from ``points`` (F, 2B, 3); ``cerv`` is the mean of the two
    arms' roots on the spine, ``midh`` the mid-point of the hips."""
    out = {k: points[:, v] for k, v in bm.joints.items() if not k.startswith("cerv_")}
    out["cerv"] = 0.5 * (points[:, bm.joints["cerv_a"]] + points[:, bm.joints["cerv_b"]])
    out["midh"] = 0.5 * (out["hip_l"] + out["hip_r"])
    out["mids"] = 0.5 * (out["shoulder_l"] + out["shoulder_r"])
    return out


# ---------------------------------------------------------------------------------------------------
# Segment tables and the COM
# ---------------------------------------------------------------------------------------------------

def _segments(p: dict[str, np.ndarray], table: str) -> list[tuple[float, np.ndarray]]:
    """(mass fraction, CM (F, 3)) of every segment with ``table`` = "de_leva" or "dempster"."""
    out: list[tuple[float, np.ndarray]] = []
    if table == "de_leva":
        t = DE_LEVA["male"]
        out.append((t["head"][0], p["head_top"] + t["head"][1] * (p["cerv"] - p["head_top"])))
        lengths = np.asarray(TRUNK_LENGTHS["male"], float)
        cuts = np.concatenate([[0.0], np.cumsum(lengths) / lengths.sum()])
        for k, part in enumerate(("upper_trunk", "middle_trunk", "lower_trunk")):
            a = p["cerv"] + cuts[k] * (p["midh"] - p["cerv"])
            b = p["cerv"] + cuts[k + 1] * (p["midh"] - p["cerv"])
            out.append((t[part][0], a + t[part][1] * (b - a)))
    elif table == "dempster":
        t = DEMPSTER
        ear = p["cerv"] + EAR_CANAL_FRACTION * (p["head_top"] - p["cerv"])
        out.append((t["head"][0], p["cerv"] + t["head"][1] * (ear - p["cerv"])))
        out.append((t["trunk"][0], p["midh"] + t["trunk"][1] * (p["mids"] - p["midh"])))
    else:
        raise ValueError(f"unknown segment table {table!r}")
    for s in SIDES:
        knuckle = p[f"wrist_{s}"] + KNUCKLE_FRACTION * (p[f"hand_tip_{s}"] - p[f"wrist_{s}"])
        ends = {"upper_arm": (p[f"shoulder_{s}"], p[f"elbow_{s}"]),
                "forearm": (p[f"elbow_{s}"], p[f"wrist_{s}"]),
                "hand": (p[f"wrist_{s}"], knuckle), "thigh": (p[f"hip_{s}"], p[f"knee_{s}"]),
                "shank": (p[f"knee_{s}"], p[f"ankle_{s}"]), "foot": (p[f"ankle_{s}"], p[f"toe_{s}"])}
        for seg, (a, b) in ends.items():
            m, c = t[seg]
            out.append((m, a + c * (b - a)))
    return out


TABLES: tuple[str, ...] = ("de_leva", "dempster")


def com(p: dict[str, np.ndarray], table: str) -> np.ndarray:
    """Whole-body COM (F, 3): the mass-weighted mean of the segments' CMs (Section IV) with ``table``."""
    segs = _segments(p, table)
    total = sum(m for m, _ in segs)
    return sum(m * c for m, c in segs) / total


def support_margin(point: np.ndarray, support: np.ndarray) -> float:
    """Signed distance (same units) of ``point`` (2,) to the convex hull of ``support`` (N, 2): positive
    inside; for fewer than three points or collinear ones, minus the distance to the point or segment."""
    pts = np.asarray(support, float).reshape(-1, 2)
    q = np.asarray(point, float)[:2]
    if len(pts) == 0:
        return float("nan")
    try:
        hull = ConvexHull(pts)
        eq = hull.equations            # n . x + d <= 0 inside, |n| = 1
        inside = -(eq[:, :2] @ q + eq[:, 2])
        if inside.min() >= 0:
            return float(inside.min())
        verts = pts[hull.vertices]
        ring = np.vstack([verts, verts[:1]])
    except (QhullError, ValueError):
        # Degenerate: a point or a line; the distance to its extent.
        c = pts.mean(0)
        u, s, vt = np.linalg.svd(pts - c)
        d = vt[0]
        t = (pts - c) @ d
        ring = np.vstack([c + t.min() * d, c + t.max() * d])
    a, b = ring[:-1], ring[1:]
    ab = b - a
    den = np.einsum("ij,ij->i", ab, ab)
    tt = np.divide(np.einsum("ij,ij->i", q - a, ab), den, out=np.zeros(len(a)), where=den > 0).clip(0, 1)
    return -float(np.linalg.norm(a + tt[:, None] * ab - q, axis=1).min())


# ---------------------------------------------------------------------------------------------------
# Rotations and speeds
# ---------------------------------------------------------------------------------------------------

def local_rotations(pose_matrices: np.ndarray, parents: Sequence[int]) -> np.ndarray:
    """(F, B, 3, 3) each bone's rotation relative to its parent (its own pose space for a root), from
    pose-space matrices (F, B, 4, 4), with any scale taken out."""
    m = np.asarray(pose_matrices, float)[..., :3, :3]
    m = m / np.linalg.norm(m, axis=-2, keepdims=True)
    par = np.asarray(parents, int)
    out = m.copy()
    has = par >= 0
    out[:, has] = np.swapaxes(m[:, par[has]], -1, -2) @ m[:, has]
    return out


def angular_velocity(rot: np.ndarray, fps: float) -> np.ndarray:
    """(F-1, B, 3) angular velocity (deg/s) between successive frames of rotations (F, B, 3, 3): the
    rotation vector of ``R[f+1] @ R[f]^T`` (angle from the trace, axis from the skew part) times the
    frame rate."""
    rel = rot[1:] @ np.swapaxes(rot[:-1], -1, -2)
    ang = np.arccos(((np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0).clip(-1.0, 1.0))
    skew = np.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0],
                     rel[..., 1, 0] - rel[..., 0, 1]], axis=-1)
    norm = np.linalg.norm(skew, axis=-1, keepdims=True)
    axis = np.divide(skew, norm, out=np.zeros_like(skew), where=norm > 1e-12)
    return np.degrees(ang)[..., None] * axis * float(fps)


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angle (deg) between rotation matrices ``a`` and ``b`` (..., 3, 3)."""
    rel = np.swapaxes(a, -1, -2) @ b
    tr = np.trace(rel, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(((tr - 1.0) / 2.0).clip(-1.0, 1.0)))


def swept_first_contact(ball: np.ndarray, radius: float, capsules: np.ndarray, radii: np.ndarray,
                        substeps: int = SUBSTEPS) -> tuple[int, float] | None:
    """The first capsule the ball touches, and when: (capsule index, fractional frame offset) or None.

    Args:
        ball: (F, 3) ball centre per frame.
        radius: ball radius (same units).
        capsules: (F, C, 2, 3) each capsule's axis end points per frame.
        radii: (C,) capsule radii.
        substeps: samples per frame interval; ball and body move linearly between frames.
    """
    ball = np.asarray(ball, float)
    cap = np.asarray(capsules, float)
    if len(ball) == 0:
        return None
    t = np.arange(substeps) / substeps
    if len(ball) == 1:
        bs, cs, times = ball, cap, np.zeros(1)
    else:
        bs = (ball[:-1, None] * (1 - t)[None, :, None] + ball[1:, None] * t[None, :, None]).reshape(-1, 3)
        cs = (cap[:-1, None] * (1 - t)[None, :, None, None, None]
              + cap[1:, None] * t[None, :, None, None, None]).reshape(-1, *cap.shape[1:])
        times = (np.arange(len(ball) - 1)[:, None] + t[None, :]).reshape(-1)
        bs, cs = np.vstack([bs, ball[-1:]]), np.concatenate([cs, cap[-1:]])
        times = np.append(times, len(ball) - 1)
    a, b = cs[:, :, 0], cs[:, :, 1]
    ab = b - a
    den = np.einsum("scj,scj->sc", ab, ab)
    rel = bs[:, None] - a
    u = np.divide(np.einsum("scj,scj->sc", rel, ab), den, out=np.zeros(den.shape), where=den > 0).clip(0, 1)
    d = np.linalg.norm(a + u[..., None] * ab - bs[:, None], axis=-1)
    hit = d <= radius + np.asarray(radii, float)[None, :]
    rows = np.nonzero(hit.any(1))[0]
    if len(rows) == 0:
        return None
    s = int(rows[0])
    c = int(np.argmin(np.where(hit[s], d[s] - radii, np.inf)))
    return c, float(times[s])


def capsules(p: dict[str, np.ndarray]) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(names, (F, C, 2, 3) axis end points, (C,) radius as a fraction of stature) of the body's capsules."""
    head_c = p["cerv"] + 0.55 * (p["head_top"] - p["cerv"])
    up = p["head_top"] - p["cerv"]
    segs: list[tuple[str, np.ndarray, np.ndarray]] = [
        ("head", head_c, p["head_top"] - 0.35 * up), ("neck", p["cerv"], head_c),
        ("trunk", p["cerv"], p["midh"])]
    for s in SIDES:
        segs += [(f"clavicle_{s}", p["cerv"], p[f"shoulder_{s}"]),
                 (f"upper_arm_{s}", p[f"shoulder_{s}"], p[f"elbow_{s}"]),
                 (f"forearm_{s}", p[f"elbow_{s}"], p[f"wrist_{s}"]),
                 (f"hand_{s}", p[f"wrist_{s}"], p[f"hand_tip_{s}"]),
                 (f"thigh_{s}", p[f"hip_{s}"], p[f"knee_{s}"]),
                 (f"shank_{s}", p[f"knee_{s}"], p[f"ankle_{s}"]),
                 (f"foot_{s}", p[f"ankle_{s}"], p[f"toe_{s}"])]
    names = [n for n, _, _ in segs]
    ends = np.stack([np.stack([a, b], axis=1) for _, a, b in segs], axis=1)
    radii = np.array([CAPSULE_RADII[n[:-2] if n.endswith(("_l", "_r")) else n] for n in names])
    return names, ends, radii


# ---------------------------------------------------------------------------------------------------
# The checks
# ---------------------------------------------------------------------------------------------------

@dataclass
class Motion:
    """One motion as Blender evaluated it, on frames ``frames`` (F,): ``points`` (F, 2B, 3) bone heads then
    tails in world space (units), ``rot`` (F, B, 3, 3) parent-relative rotations."""

    frames: np.ndarray
    points: np.ndarray
    rot: np.ndarray


def _figure(check: str, value, bound, ok, unit: str, **extra) -> dict:
    return {"check": check, "value": value, "bound": bound, "pass": ok, "unit": unit, **extra}


def _f(x) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)


def _seam(jumps_res: np.ndarray, jumps_cap: np.ndarray, k: int, floor: float) -> tuple[float, float, int]:
    """(jump, bound, bone) of the bone whose jump at key ``k`` (its largest on frames ``k-1..k+1``) most
    exceeds its own bound (:data:`SEAM_FACTOR` x the larger of its jumps at the neighbouring frames and
    the capture's jump at the key, plus ``floor``), from per-frame per-bone jumps (F, B), NaN where
    undefined."""
    n = len(jumps_res)
    at = [j for j in (k - 1, k, k + 1) if 0 <= j < n and np.isfinite(jumps_res[j]).all()]
    nb = [j for d in SEAM_NEIGHBOURS for j in (k - d, k + d)
          if 0 <= j < n and np.isfinite(jumps_res[j]).all()]
    if not at:
        return float("nan"), float("nan"), -1
    val = jumps_res[at].max(0)
    neigh = jumps_res[nb].max(0) if nb else np.zeros_like(val)
    bound = SEAM_FACTOR * np.maximum(neigh, jumps_cap[at].max(0)) + floor
    bone = int(np.argmax(val - bound))
    return float(val[bone]), float(bound[bone]), bone


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    out, start = [], None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        elif not m and start is not None:
            out.append((start, i))
            start = None
    if start is not None:
        out.append((start, len(mask)))
    return out


@dataclass
class _Window:
    """The capture and the result trimmed to the measured window, with the frames of the phases."""

    capture: Motion
    result: Motion
    ball: np.ndarray | None
    bm: BodyMap
    phases: dict[str, float]
    fps: float
    mpu: float
    floors: dict[str, np.ndarray]   # side -> (F,) the floor under the foot (m) on each frame

    @property
    def frames(self) -> np.ndarray:
        return self.capture.frames

    @property
    def nf(self) -> int:
        return len(self.capture.frames)

    def at(self, name: str) -> int:
        return int(np.clip(np.searchsorted(self.frames, float(self.phases[name]) - 1e-6), 0, self.nf - 1))

    @property
    def w0(self) -> int:
        return self.at("recognize")

    @property
    def w1(self) -> int:
        return self.at("return")

    @property
    def win(self) -> slice:
        return slice(self.w0, max(self.w1, self.w0 + 1))

    @property
    def hold(self) -> int:
        """Where the return starts: the release of a simulated impact (Section V-C), else the hold's end."""
        if "release" in self.phases:
            return self.at("release")
        return self.at("hold_end") if "hold_end" in self.phases else self.at("impact")

    @property
    def moves(self) -> np.ndarray:
        """Indices of the frame-to-frame steps in [recognize, return] that the speed bounds judge: all but
        those touching a simulated impact (from the frame before the contact to the release), where the
        ball's hit sets the speed (Section V-C), not the synthesis."""
        steps = np.arange(self.w0, max(self.w1, self.w0 + 1))
        if "contact" in self.phases and "release" in self.phases:
            c, r = self.at("contact"), self.at("release")
            steps = steps[(steps < c - 1) | (steps >= r)]
        return steps if len(steps) else np.arange(self.w0, self.w0 + 1)


def foot_floors(capture: Motion, bm: BodyMap, fps: float, metres_per_unit: float) -> dict[str, np.ndarray]:
    """Side -> (F,) the floor (m) under each foot of ``capture`` (every frame of the clip) on each frame:
    where the capture rests that foot around then (:data:`FLOOR_WINDOW_S`), the floor the feet are
    measured against (Section III-B)."""
    mpu = float(metres_per_unit)
    feet = {s: capture.points[:, bm.feet[s]] * mpu for s in SIDES}
    lows = {s: p[..., 2].min(1) for s, p in feet.items()}
    out = {}
    for s in SIDES:
        pts, low = feet[s], lows[s]
        nf = len(low)
        other = np.min([lows[o] for o in SIDES if o != s], axis=0)
        v = np.linalg.norm(np.gradient(pts.mean(1), axis=0), axis=-1) * fps if nf >= 2 else np.zeros(nf)
        rest = np.zeros(nf, bool)
        for a, b in _runs(v < FLOOR_STILL_M_S):
            rest[a:b] = b - a >= max(FLOOR_MIN_STILL, FLOOR_REST_S * fps)
        still = np.flatnonzero(rest & (low <= other + FLOOR_RAISED_M))
        if len(still) < FLOOR_MIN_STILL:
            out[s] = np.full(nf, float(np.percentile(low, FLOOR_PERCENTILE)))
            continue
        half = FLOOR_WINDOW_S * fps
        lo = np.searchsorted(still, np.arange(nf) - half - 1e-9)
        hi = np.searchsorted(still, np.arange(nf) + half + 1e-9)
        floor = np.empty(nf)
        for k in range(nf):
            if hi[k] - lo[k] >= FLOOR_MIN_STILL:
                floor[k] = np.percentile(low[still[lo[k]:hi[k]]], FLOOR_REST_PERCENTILE)
            else:
                near = still[np.argsort(np.abs(still - k), kind="stable")[:FLOOR_MIN_STILL]]
                floor[k] = np.percentile(low[near], FLOOR_REST_PERCENTILE)
        out[s] = floor
    return out


def _trimmed(capture: Motion, result: Motion, bm: BodyMap, phases: dict[str, float], fps: float,
             metres_per_unit: float, ball: np.ndarray | None) -> _Window:
    """The window [recognize - READ_PAD, return + READ_PAD] of both motions; the floor under each foot
    is taken over the whole capture first."""
    frames = np.asarray(capture.frames, float)
    nf = len(frames)
    if nf < 3:
        raise QualityError("too few frames to measure")
    mpu = float(metres_per_unit)
    floors = foot_floors(capture, bm, fps, mpu)
    whole = _Window(capture, result, None, bm, phases, fps, mpu, floors)
    lo, hi = max(0, whole.w0 - READ_PAD), min(nf, whole.w1 + READ_PAD + 1)
    j = int(np.searchsorted(np.asarray(result.frames, float), frames[lo] - 1e-6))
    if (result.points.shape[1:] != capture.points.shape[1:] or len(result.frames) < j + hi - lo
            or not np.allclose(result.frames[j:j + hi - lo], frames[lo:hi])):
        raise QualityError("the result was not read on the capture's frames and bones around the window")
    return _Window(capture=Motion(frames[lo:hi], capture.points[lo:hi], capture.rot[lo:hi]),
                   result=Motion(frames[lo:hi], result.points[j:j + hi - lo], result.rot[j:j + hi - lo]),
                   ball=None if ball is None else np.asarray(ball, float)[j:j + hi - lo],
                   bm=bm, phases=phases, fps=fps, mpu=mpu, floors={s: f[lo:hi] for s, f in floors.items()})


def _bone_speed_figures(w: _Window, om_res: np.ndarray, om_cap: np.ndarray) -> dict[str, dict]:
    """Each bone's peak angular speed over [recognize, return] against the capture's fastest bone."""
    names, frames = w.bm.names, w.frames
    sp_res, sp_cap = np.linalg.norm(om_res, axis=-1), np.linalg.norm(om_cap, axis=-1)
    rows = w.moves
    peak_res, peak_cap = sp_res[rows].max(0), sp_cap[w.win].max(0)
    cap_fast = float(peak_cap.max())
    bound = max(BONE_SPEED_FACTOR * cap_fast, BONE_SPEED_MIN_DEG_S)
    order = np.argsort(-peak_res)[:5]
    worst = [{"bone": names[b], "deg_s": float(peak_res[b]), "capture_deg_s": float(peak_cap[b]),
              "frame": float(frames[rows[int(np.argmax(sp_res[rows, b]))]])} for b in order]
    return {"bone_speed": _figure("bone_speed", float(peak_res.max()), bound, float(peak_res.max()) <= bound,
                                  "deg/s", capture_fastest=cap_fast,
                                  capture_fastest_bone=names[int(np.argmax(peak_cap))], worst=worst)}


def _position_jumps(h: np.ndarray, fps: float) -> np.ndarray:
    """(F, B) change of each point's velocity (m/s) across each frame; NaN at the ends."""
    j = np.full(h.shape[:2], np.nan)
    j[1:-1] = np.linalg.norm(h[2:] - 2 * h[1:-1] + h[:-2], axis=-1) * fps
    return j


def _angular_jumps(om: np.ndarray, nf: int) -> np.ndarray:
    """(F, B) change of each bone's angular velocity (deg/s) across each frame; NaN at the ends."""
    j = np.full((nf, om.shape[1]), np.nan)
    j[1:-1] = np.linalg.norm(om[1:] - om[:-1], axis=-1)
    return j


def _seam_and_pelvis_figures(w: _Window, om_res: np.ndarray, om_cap: np.ndarray) -> dict[str, dict]:
    """Jumps of position and angular velocity at every key, and the pelvis's peak speed in the window."""
    names, frames, nbones, fps = w.bm.names, w.frames, w.bm.n_bones, w.fps
    heads_res = w.result.points[:, :nbones] * w.mpu
    heads_cap = w.capture.points[:, :nbones] * w.mpu
    pj_res, pj_cap = _position_jumps(heads_res, fps), _position_jumps(heads_cap, fps)
    aj_res, aj_cap = _angular_jumps(om_res, w.nf), _angular_jumps(om_cap, w.nf)
    keys = {"recognize": w.w0, "sustain": w.at("sustain")}
    if float(w.phases["return"]) <= frames[-1] + 1e-6:     # (a clip can end before the return does)
        keys["return"] = w.w1
    if w.phases.get("startle") is not None:
        keys["startle"] = w.at("startle")
    figs: dict[str, dict] = {}
    for key, k in keys.items():
        v, b, bone = _seam(pj_res, pj_cap, k, SEAM_FLOOR_M_S)
        figs[f"seam_{key}_position"] = _figure("seam_position", _f(v), _f(b), bool(v <= b), "m/s",
                                               frame=float(frames[k]),
                                               bone=names[bone] if bone >= 0 else None)
        v, b, bone = _seam(aj_res, aj_cap, k, SEAM_FLOOR_DEG_S)
        figs[f"seam_{key}_angular"] = _figure("seam_angular", _f(v), _f(b), bool(v <= b), "deg/s",
                                              frame=float(frames[k]), bone=names[bone] if bone >= 0 else None)
    pel = w.bm.pelvis_bone
    pv_res = np.linalg.norm(np.diff(heads_res[:, pel], axis=0), axis=-1) * fps
    pv_cap = np.linalg.norm(np.diff(heads_cap[:, pel], axis=0), axis=-1) * fps
    rows = w.moves
    pr, pc = float(pv_res[rows].max()), float(pv_cap[w.win].max())
    pb = PELVIS_FACTOR * pc + PELVIS_ADD_M_S
    figs["pelvis_speed"] = _figure("pelvis_speed", pr, pb, pr <= pb, "m/s", capture=pc, bone=names[pel],
                                   frame=float(frames[rows[int(np.argmax(pv_res[rows]))]]))
    return figs


def _planted_lift_and_slide(w: _Window, planted: np.ndarray, low_r: np.ndarray, low_c: np.ndarray,
                            cen_r: np.ndarray, cen_c: np.ndarray) -> tuple[float, float, float | None,
                                                                           float | None, int]:
    """(lift m, slide m, their frames, planted frames) of a foot over the capture's planted runs."""
    mask = np.zeros(w.nf, bool)
    mask[w.w0:w.w1 + 1] = planted[w.w0:w.w1 + 1]
    lift, slide, lift_f, slide_f = 0.0, 0.0, None, None
    for a, b in _runs(mask):
        rise = low_r[a:b] - low_c[a:b]
        i = int(np.argmax(rise))
        if rise[i] > lift:
            lift, lift_f = float(rise[i]), float(w.frames[a + i])
        d = (cen_r[a:b, :2] - cen_r[a, :2]) - (cen_c[a:b, :2] - cen_c[a, :2])
        dn = np.linalg.norm(d, axis=1)
        i = int(np.argmax(dn))
        if dn[i] > slide:
            slide, slide_f = float(dn[i]), float(w.frames[a + i])
    return lift, slide, lift_f, slide_f, int(mask.sum())


def _feet_figures(w: _Window) -> dict[str, dict]:
    """Feet on the floor at the sustain key and the impact, planted feet's lift and slide, the return's
    foot speeds against the capture's fastest foot in the window."""
    mpu, fps, frames = w.mpu, w.fps, w.frames
    fast_cap = 0.0
    foot = {}
    for s in SIDES:
        idx = w.bm.feet[s]
        cen_c = w.capture.points[:, idx].mean(1) * mpu
        fast_cap = max(fast_cap, float((np.linalg.norm(np.diff(cen_c, axis=0), axis=-1) * fps)[w.win].max()))
        foot[s] = (w.result.points[:, idx, 2].min(1) * mpu, w.capture.points[:, idx, 2].min(1) * mpu,
                   w.result.points[:, idx].mean(1) * mpu, cen_c)
    figs: dict[str, dict] = {}
    for s in SIDES:
        low_r, low_c, cen_r, cen_c = foot[s]
        floor = w.floors[s]
        for key in ("sustain", "impact"):
            k = w.at(key)
            h, hc = float(low_r[k] - floor[k]), float(low_c[k] - floor[k])
            as_capture = abs(hc) <= PLANT_HEIGHT_M and abs(h - hc) <= FOOT_TOL_M
            figs[f"foot_height_{key}_{s}"] = _figure("foot_height", h, FOOT_TOL_M,
                                                     abs(h) <= FOOT_TOL_M or as_capture, "m", capture=hc,
                                                     as_capture=as_capture, frame=float(frames[k]))
        vh_c = np.linalg.norm(np.gradient(cen_c[:, :2], axis=0), axis=-1) * fps
        planted = ((low_c - floor) <= PLANT_HEIGHT_M) & (vh_c <= PLANT_SPEED_M_S)
        lift, slide, lift_f, slide_f, n_planted = _planted_lift_and_slide(w, planted, low_r, low_c,
                                                                          cen_r, cen_c)
        figs[f"planted_lift_{s}"] = _figure("planted_lift", lift, FOOT_TOL_M, lift <= FOOT_TOL_M, "m",
                                            frame=lift_f, planted_frames=n_planted)
        figs[f"planted_slide_{s}"] = _figure("planted_slide", slide, FOOT_TOL_M, slide <= FOOT_TOL_M, "m",
                                             frame=slide_f, planted_frames=n_planted)
        v_r = np.linalg.norm(np.diff(cen_r, axis=0), axis=-1) * fps
        seg = slice(w.hold, max(w.w1, w.hold + 1))
        peak = float(v_r[seg].max()) if len(v_r[seg]) else 0.0
        rb = RETURN_FOOT_FACTOR * fast_cap
        figs[f"return_foot_speed_{s}"] = _figure("return_foot_speed", peak, rb, peak <= rb, "m/s",
                                                 capture_fastest=fast_cap)
    return figs


def _balance_figures(w: _Window, pts_r: dict[str, np.ndarray], pts_c: dict[str, np.ndarray]
                     ) -> dict[str, dict]:
    """The COM's support margin at the sustain key and the impact against the capture's, per table."""
    mpu = w.mpu
    figs: dict[str, dict] = {}
    for key in ("sustain", "impact"):
        k = w.at(key)
        for table in TABLES:
            margins = []
            for motion, pts in ((w.result, pts_r), (w.capture, pts_c)):
                c = com({n: v[k:k + 1] for n, v in pts.items()}, table)[0] * mpu
                support = [motion.points[k, w.bm.feet[s]] * mpu for s in SIDES
                           if motion.points[k, w.bm.feet[s], 2].min() * mpu - w.floors[s][k]
                           <= SUPPORT_HEIGHT_M]
                margins.append(support_margin(c[:2], np.vstack(support)[:, :2]) if support else float("nan"))
            mr, mc = margins
            if np.isnan(mr):
                ok = bool(np.isnan(mc))
            else:
                ok = bool(mr >= 0.0 or np.isnan(mc) or mr >= mc - MARGIN_TOL_M)
            figs[f"balance_{key}_{table}"] = _figure("balance", _f(mr), _f(mc), ok, "m", capture=_f(mc),
                                                     frame=float(w.frames[k]), table=table)
    return figs


def _contact_figure(w: _Window, pts_r: dict[str, np.ndarray], ball_radius_m: float, head_threat: bool,
                    stature_m: float) -> dict[str, dict]:
    """The first body part along the ball's path, swept between frames."""
    w0, w1 = w.w0, w.w1
    cnames, ends, frac = capsules({n: v[w0:w1 + 1] for n, v in pts_r.items()})
    hit = swept_first_contact(np.asarray(w.ball, float)[w0:w1 + 1], ball_radius_m / w.mpu, ends,
                              frac * stature_m / w.mpu)
    part = None if hit is None else cnames[hit[0]]
    when = None if hit is None else float(w.frames[w0] + hit[1])
    blocked = part is not None and part.rsplit("_", 1)[0] in ARM_PARTS
    return {"first_contact": _figure("first_contact", part, "an arm segment" if head_threat else None,
                                     blocked if head_threat else None, "", frame=when,
                                     ball_radius_m=float(ball_radius_m), impact=float(w.phases["impact"]))}


def _return_figure(w: _Window) -> dict[str, dict]:
    """The displacement from the capture after the hold falls monotonically (Section V-B's return)."""
    hold, w1 = w.hold, w.w1
    disp = angle_between(w.result.rot[hold:w1 + 1], w.capture.rot[hold:w1 + 1]).mean(1)
    growth = np.diff(disp)
    bad = np.nonzero(growth > RETURN_GROWTH_TOL_DEG)[0]
    return {"return_monotonic": _figure("return_monotonic", float(growth.max()) if len(growth) else 0.0,
                                        RETURN_GROWTH_TOL_DEG, len(bad) == 0, "deg/frame",
                                        frames_growing=[float(w.frames[hold + 1 + i]) for i in bad],
                                        start_deg=float(disp[0]) if len(disp) else 0.0)}


def evaluate(capture: Motion, result: Motion, bm: BodyMap, phases: dict[str, float], fps: float,
             metres_per_unit: float, ball: np.ndarray | None = None, ball_radius_m: float | None = None,
             head_threat: bool = True, stature_m: float = 1.75) -> dict:
    """Every motion-quality figure of ``result`` against ``capture``, with its bound and flag.

    Args:
        capture: the source on every frame of the clip (the floor under each foot is taken over all).
        result: the bake on at least the capture's frames from ``recognize - READ_PAD`` to
            ``return + READ_PAD`` (no measure looks further out).
        phases: frame of ``recognize``, ``sustain``, ``impact``, ``hold_end``, ``return`` and optionally
            ``startle``.
        ball: the threat's centre (units) on the result's frames, or None to skip the contact test.
        ball_radius_m: the threat's radius in metres.
        head_threat: whether the threat aims at the head (the block is judged only then).
        stature_m: the character's height (m), which sizes the body's capsules.

    Returns a dict: ``figures`` (name -> ``{check, value, bound, pass, unit, ...}``), ``failed`` (names),
    ``pass`` and the phases and scale used.
    """
    w = _trimmed(capture, result, bm, phases, fps, metres_per_unit, ball)
    om_res, om_cap = angular_velocity(w.result.rot, fps), angular_velocity(w.capture.rot, fps)
    pts_r, pts_c = body_points(bm, w.result.points), body_points(bm, w.capture.points)
    figs = {**_bone_speed_figures(w, om_res, om_cap), **_seam_and_pelvis_figures(w, om_res, om_cap),
            **_feet_figures(w), **_balance_figures(w, pts_r, pts_c)}
    if w.ball is not None and ball_radius_m is not None:
        figs.update(_contact_figure(w, pts_r, ball_radius_m, head_threat, stature_m))
    figs.update(_return_figure(w))
    failed = [n for n, f in figs.items() if f["pass"] is False]
    return {"figures": figs, "failed": failed, "pass": not failed,
            "phases": {k: float(v) for k, v in phases.items() if v is not None},
            "fps": float(fps), "metres_per_unit": w.mpu}


def readout(report: dict) -> list[str]:
    """A short readout of a :func:`evaluate` report, a few lines for the console or the Bake panel."""
    figs = report["figures"]

    def mark(ok) -> str:
        return "ok" if ok else ("--" if ok is None else "FAIL")

    n = sum(f["pass"] is not None for f in figs.values())
    lines = [f"quality: {n - len(report['failed'])} of {n} checks pass"
             + (f" (failed: {', '.join(report['failed'][:6])}{', ...' if len(report['failed']) > 6 else ''})"
                if report["failed"] else "")]
    b = figs["bone_speed"]
    w = b["worst"][0]
    lines.append(f"bones: fastest {w['bone']} {w['deg_s']:.0f} deg/s at frame {w['frame']:g} "
                 f"(bound {b['bound']:.0f}; "
                 f"capture's fastest {b['capture_fastest']:.0f}) {mark(b['pass'])}")
    seams = [f for k, f in figs.items() if k.startswith("seam_")]
    bad = [f for f in seams if f["pass"] is False]
    p = figs["pelvis_speed"]
    seam_txt = "seams ok" if not bad else "seam jumps: " + ", ".join(
        f"{f['bone']} {f['value']:.1f} {f['unit']} at {f['frame']:g} (bound {f['bound']:.1f})"
        for f in bad[:3])
    lines.append(f"{seam_txt}; pelvis peak {p['value']:.2f} m/s (bound {p['bound']:.2f}) {mark(p['pass'])}")
    hs = [f for k, f in figs.items() if k.startswith("foot_height_impact")]
    lifts = [figs[f"planted_lift_{s}"] for s in SIDES]
    slides = [figs[f"planted_slide_{s}"] for s in SIDES]
    rets = [figs[f"return_foot_speed_{s}"] for s in SIDES]
    lines.append("feet: at impact " + "/".join(f"{f['value'] * 100:+.1f}" for f in hs) + " cm above floor; "
                 f"planted lift {max(f['value'] for f in lifts) * 100:.1f} cm, slide "
                 f"{max(f['value'] for f in slides) * 100:.1f} cm (bound 1); return foot "
                 f"{max(f['value'] for f in rets):.1f} m/s (bound {rets[0]['bound']:.1f}) "
                 f"{mark(all(f['pass'] for f in hs + lifts + slides + rets))}")
    bal = [figs[f"balance_impact_{t}"] for t in TABLES]
    lines.append("balance at impact: COM margin " + ", ".join(
        f"{t} {_cm(f['value'])} vs capture {_cm(f['capture'])}" for t, f in zip(TABLES, bal, strict=True))
        + f" {mark(all(f['pass'] for f in bal))}")
    fc = figs.get("first_contact")
    if fc is not None:
        where = "nothing" if fc["value"] is None else f"{fc['value']} at frame {fc['frame']:.1f}"
        lines.append(f"first contact: {where} (ball radius {fc['ball_radius_m'] * 100:.1f} cm, impact "
                     f"{fc['impact']:g}) {mark(fc['pass'])}")
    r = figs["return_monotonic"]
    lines.append("return: " + ("displacement falls monotonically" if r["pass"] else
                               f"displacement grows on {len(r['frames_growing'])} frames "
                               f"(max +{r['value']:.1f} "
                               f"deg/frame, first at {r['frames_growing'][0]:g})") + f" {mark(r['pass'])}")
    return lines


def _cm(v) -> str:
    return "none" if v is None else f"{v * 100:+.1f} cm"
