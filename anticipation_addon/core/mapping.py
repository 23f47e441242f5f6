"""Automatic mapping of a humanoid armature onto the paper's skeleton roles (Section III-B, Fig. 3).

The paper's character is a hierarchy rooted at the pelvis (Section III-B, Fig. 3): waist, back, neck
and head up the spine, clavicle, shoulder, elbow and wrist down each arm, hip, knee, ankle and toe down
each leg.  Real armatures name their bones in many ways, and the same name means different joints in
different conventions (``LeftShoulder`` is the clavicle in MotionBuilder naming and the upper arm in
3dsMax naming), so :func:`auto_map` goes by the hierarchy and the rest geometry.  Names are one of
three votes for the side (left/right), pick the head bone on the head chain when one is called
``head``, and veto heel bones as toes; with every bone renamed, the seven clips and the Rigify
meta-rig still map the same (tests/test_mapping.py).

Only bone-to-bone distances along the hierarchy (the BVH offsets) are used to find limbs and joints:
they are the same in any rest pose.  This matters: the Reallusion CC_Base clip's rest pose has its
arms and legs pointing *up*, and the 3dsMax CMU clip's arms point down.

Steps of :func:`auto_map`:

1. Long-branch decomposition.  From each root the chain follows the child that reaches farthest;
   every other child starts a new branch.  The tips of the long branches (at least 30 % of the
   longest) are the candidate extremities (feet, hands, head, maybe a tail or a prop).
2. Limbs.  Four candidate tips are chosen that split into two pairs the way a humanoid's limbs do
   (one pair's lowest common ancestor is not an ancestor of the other pair), each pair mirrored (its
   two members within 20 % of each other in length from their common ancestor) and each limb made of
   at least two long bones (each over 20 % of the limb: thigh and shin, upper arm and forearm; a face
   contour, a tail or a skirt of many short bones is not a limb).  Of these, the longest four win.
   The arms are the pair whose common ancestor (the chest) is higher in world Z; when the two are at
   the same height, the one deeper in the hierarchy.  The pelvis is the common ancestor of the two
   pairs, the chest (end of the back) the arms' common ancestor.
3. Humanoid check.  The trunk (pelvis to chest) must be within 45 degrees of world up, or the legs
   must run along the trunk (hip to ankle within 45 degrees of the trunk axis, either sign: the
   CC_Base rest has its legs up).  A quadruped's horizontal trunk with legs hanging across it fails:
   its front limbs are not arms, and the arm roles are reported missing.
4. Spine.  The bones from the pelvis (excluded) to the chest (included) are split into waist (the
   lower half, rounded down) and back (the rest): 1 bone is the back alone, 3 bones are waist + back +
   one extra back bone.  The head chain is the chest's child (not an arm) that reaches farthest.  Its
   head bone is the one named ``head`` (``Head``, not ``HeadTop_End``); else the bone where the head's
   subtree spreads into face, jaw or eye bones (Rigify's ``spine.006``); else the chain's last bone that
   is not an end marker.  The bones between the chest and the head are the neck (+ extras).
5. Legs.  On the path pelvis -> foot tip, the two longest bone-to-bone segments are the thigh and the
   shin: the hip is the first, the knee the second, the ankle the bone at the shin's end.  Offset bones
   before the hip (``LHipJoint``, ``CC_Base_Pelvis``) are not mapped.  The toe is the ankle's child that
   reaches farthest, if it starts away from the ankle and is not a heel (Rigify's ``heel.02``).
6. Arms.  The wrist is the lowest common ancestor of the leaves near the hand's tip (the fingers; twist
   and helper leaves higher up the arm are farther away), or the arm's last bone when it has no
   fingers.  Walking back from the wrist, the elbow and shoulder are the nearest bones with long
   segments (over 25 % of the arm up to the wrist).  The first bone between the chest and the shoulder
   that is not a zero-length offset is the clavicle (any later ones are its extras).  This holds for
   MotionBuilder's clavicle, which is as long as its forearm.
7. Sides.  Three signals vote for which limb of a pair is the left one: the bone names
   (:func:`side_of`), the facing derived from the feet (the character's left is up x forward, forward
   being the ankle-to-toe direction), and Blender's convention that a rig faces -Y with its left at
   +X in armature space (true of all seven clips, the Rigify meta-rig and Mixamo imports).  Ties are
   broken so: the names decide, unless both geometric signals are clear and both contradict them;
   without usable names the feet decide, and without a clear foot direction the +X convention does.
"""

from __future__ import annotations

import itertools
import re

import numpy as np

from .caches import remember
from .roles import REQUIRED, ROLE_PARENT, ROLES, RoleMap
from .skeleton import Skeleton, contents_key

#: Candidate extremities: branches at least this fraction of the longest branch.
_LONG_BRANCH = 0.3
#: A pair of limbs is "mirrored" if their lengths from their common ancestor differ by less than this.
_PAIR_ASYMMETRY = 0.2
#: A limb's long bones are each at least this fraction of the limb (from the pair's common ancestor).
_LIMB_LONG = 0.2
#: Arm joints: elbow and shoulder segments exceed this fraction of the arm's length up to the wrist.
_ARM_LONG = 0.25
#: Leaves of the arm within this fraction of the arm's length of its tip belong to the hand.
_HAND_RADIUS = 0.25
#: A toe (or clavicle) starts at least this fraction of the limb's length away from its parent joint.
_OFFSET_MIN = 0.03
#: Cosine of the largest angle between the trunk and world up (or the legs) for an upright humanoid.
_UPRIGHT_COS = np.cos(np.radians(45.0))
#: A geometric side signal is clear when the limbs are this fraction of the limb's length apart.
_SIDE_CLEAR = 0.02


class MappingError(ValueError):
    """A rig whose roles cannot be found or a role map that is not usable (Section III-B).

    Attributes:
        missing: the required roles that could not be found (or that name bones the rig does not have),
            in the order of :data:`~.roles.ROLES`.
    """

    def __init__(self, message: str, missing: list[str] | None = None) -> None:
        self.missing: list[str] = list(missing or [])
        if self.missing and not any(r in message for r in self.missing):
            message = f"{message} (missing roles: {', '.join(self.missing)})"
        super().__init__(message)


# --------------------------------------------------------------------------------------------- names

_CAMEL = re.compile(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+")
#: Body-part words that may follow a one-letter side prefix written in lower case (``lhand``, ``rthigh``).
_PART_WORDS = (
    "hand", "arm", "forearm", "uparm", "lowarm", "shldr", "shoulder", "collar", "clavicle", "elbow",
    "wrist", "finger", "thumb", "index", "mid", "ring", "pinky", "thigh", "upleg", "lowleg", "leg",
    "shin", "knee", "calf", "foot", "ankle", "toe", "heel", "hip", "eye", "breast",
)


def _tokens(name: str) -> list[str]:
    """Words of a bone name: split on punctuation (``:``, ``_``, ``.``, spaces) and camel case."""
    out: list[str] = []
    for part in re.split(r"[^A-Za-z0-9]+", name):
        out.extend(_CAMEL.findall(part))
    return out


def side_of(name: str) -> str | None:
    """``'l'``, ``'r'`` or None: the side a bone name gives (Section III-B: clavicle/arm/leg L and R).

    Recognised: ``Left``/``Right`` anywhere as a word (``LeftArm``, ``mixamorig:LeftArm``, ``arm_left``),
    a one-letter ``L``/``R`` word (``L_Thigh``, ``CC_Base_L_Thigh``, ``thigh.L``, ``upperarm_l``,
    ``Bip01 L Thigh``), a one-letter prefix before a capitalised word (``lShldr``, ``LHipJoint``,
    ``LThumb``) or before a lower-case body-part word (``lhand``, ``rfoot``; not ``lowerback``).
    A name that says both sides, or neither, gives None.
    """
    sides: set[str] = set()
    for tok in _tokens(name):
        low = tok.lower()
        if low.startswith("left"):
            sides.add("l")
        elif low.startswith("right"):
            sides.add("r")
        elif low in ("l", "r"):
            sides.add(low)
        elif low[0] in "lr" and len(low) > 1 and low[1:].startswith(_PART_WORDS):
            sides.add(low[0])
    for m in re.finditer(r"(?:^|[^A-Za-z])([lLrR])(?=[A-Z][a-z])", name):
        sides.add(m.group(1).lower())
    return sides.pop() if len(sides) == 1 else None


def _is_head_name(name: str) -> bool:
    """A bone named as the head itself (``Head``, ``CC_Base_Head``), not its end (``HeadTop_End``)."""
    toks = [t.lower() for t in _tokens(name)]
    return "head" in toks and not {"end", "top", "nub", "tip", "site"} & set(toks)


def _is_heel_name(name: str) -> bool:
    return any(t.lower() == "heel" for t in _tokens(name))


# ------------------------------------------------------------------------------------------ topology


class _Tree:
    """Hierarchy and pose-independent distances of a skeleton (bone-to-bone offsets)."""

    def __init__(self, skel: Skeleton) -> None:
        self.skel = skel
        n = len(skel)
        self.n = n
        self.parents = np.asarray(skel.parents, dtype=int)
        self.heads = np.asarray(skel.heads, dtype=float)
        self.tails = np.asarray(skel.tails, dtype=float)
        self.children: list[list[int]] = [[] for _ in range(n)]
        for i, p in enumerate(self.parents):
            if p >= 0:
                self.children[p].append(i)
        self.depth = np.zeros(n, dtype=int)
        self.seg = np.zeros(n)  # distance from the parent's head to this bone's head
        for i, p in enumerate(self.parents):
            if p >= 0:
                self.depth[i] = self.depth[p] + 1
                self.seg[i] = float(np.linalg.norm(self.heads[i] - self.heads[p]))
        self.ext = np.linalg.norm(self.tails - self.heads, axis=1)  # a leaf's own length (its end site)
        # Farthest reach below each bone (geodesic, along the hierarchy) and the leaf realising it.
        self.reach = np.zeros(n)
        self.tip = np.arange(n)
        for i in range(n - 1, -1, -1):  # children come after their parents
            if not self.children[i]:
                self.reach[i] = self.ext[i]
                continue
            c = max(self.children[i], key=lambda k: self.seg[k] + self.reach[k])
            self.reach[i] = self.seg[c] + self.reach[c]
            self.tip[i] = self.tip[c]
        m = np.asarray(skel.object_matrix, dtype=float)
        self.scale = max(float(self.reach.max()), 1e-12)  # the skeleton's size, for tolerances
        self.world_heads = self.heads @ m[:3, :3].T + m[:3, 3]
        self.linear = m[:3, :3]

    def ancestors_or_self(self, i: int) -> list[int]:
        out = [i]
        while self.parents[out[-1]] >= 0:
            out.append(int(self.parents[out[-1]]))
        return out

    def is_ancestor(self, a: int, b: int) -> bool:
        """True if ``a`` is ``b`` or one of its ancestors."""
        while b >= 0:
            if b == a:
                return True
            b = int(self.parents[b])
        return False

    def lca(self, *bones: int) -> int | None:
        common = None
        for b in bones:
            anc = self.ancestors_or_self(b)
            common = anc if common is None else [a for a in common if a in set(anc)]
        return common[0] if common else None

    def path(self, top: int, bottom: int) -> list[int]:
        """Bones strictly below ``top`` down to ``bottom`` (included), parents first."""
        out = []
        b = bottom
        while b != top:
            if b < 0:
                raise ValueError("not a descendant")
            out.append(b)
            b = int(self.parents[b])
        return out[::-1]

    def geodesic(self, top: int, bottom: int) -> float:
        """Distance along the hierarchy from ``top``'s head to ``bottom``'s head."""
        return float(sum(self.seg[b] for b in self.path(top, bottom)))

    def end_point(self, leaf: int) -> np.ndarray:
        return self.tails[leaf] if not self.children[leaf] else self.heads[leaf]

    def segments(self, path: list[int]) -> np.ndarray:
        """Each path bone's length to the next path bone's head (the last one: its own length)."""
        out = np.empty(len(path))
        for k, b in enumerate(path):
            out[k] = self.seg[path[k + 1]] if k + 1 < len(path) else self.ext[b]
        return out

    def leaves_under(self, i: int) -> list[int]:
        out, stack = [], [i]
        while stack:
            b = stack.pop()
            if self.children[b]:
                stack.extend(self.children[b])
            else:
                out.append(b)
        return out

    def branches(self) -> list[tuple[float, int, int]]:
        """Long-branch decomposition: (length, start bone, tip leaf) of every branch, longest first."""
        out = []
        for i in range(self.n):
            p = self.parents[i]
            if p < 0:
                out.append((float(self.reach[i]), i, int(self.tip[i])))
                continue
            best = max(self.children[p], key=lambda k: self.seg[k] + self.reach[k])
            if i != best:
                out.append((float(self.seg[i] + self.reach[i]), i, int(self.tip[i])))
        out.sort(key=lambda t: -t[0])
        return out


# ------------------------------------------------------------------------------------------- mapping

_ARM_ROLES = ("shoulder_l", "elbow_l", "wrist_l", "shoulder_r", "elbow_r", "wrist_r")


def _limb_length(t: _Tree, top: int, tip: int) -> float:
    """Length along the hierarchy from ``top``'s head to the end of leaf ``tip``."""
    return t.geodesic(top, tip) + float(t.ext[tip])


def _limb_like(t: _Tree, top: int, tip: int) -> bool:
    """A limb has at least two long bones (thigh and shin, upper arm and forearm), unlike a face
    contour, a tail or a skirt made of many short ones."""
    seg = t.segments(t.path(top, tip))
    return int(np.count_nonzero(seg >= _LIMB_LONG * seg.sum())) >= 2


def _find_limbs(t: _Tree) -> tuple[tuple[int, int], tuple[int, int]]:
    """Tips of (arm, arm) and (leg, leg), or MappingError.  See the module docstring, steps 1-2."""
    br = t.branches()
    longest = br[0][0] if br else 0.0
    cands = [tip for length, _, tip in br if longest > 0 and length >= _LONG_BRANCH * longest][:10]
    if len(cands) < 4:
        raise MappingError(
            f"not a humanoid: found {len(cands)} limb-like chain(s), a humanoid needs two legs and two arms",
            list(REQUIRED))
    best = None
    for four in itertools.combinations(cands, 4):
        a, b, c, d = four
        for (p, q), (r, s) in (((a, b), (c, d)), ((a, c), (b, d)), ((a, d), (b, c))):
            l1, l2 = t.lca(p, q), t.lca(r, s)
            if l1 is None or l2 is None or t.lca(l1, l2) is None or l1 in (p, q) or l2 in (r, s):
                continue
            split = not (t.is_ancestor(l1, r) or t.is_ancestor(l1, s)) or not (
                t.is_ancestor(l2, p) or t.is_ancestor(l2, q))
            if not split:
                continue
            lengths = [_limb_length(t, top, x) for (x, top) in ((p, l1), (q, l1), (r, l2), (s, l2))]
            if min(lengths) <= 0:
                continue
            if max(abs(lengths[0] - lengths[1]) / max(lengths[:2]),
                   abs(lengths[2] - lengths[3]) / max(lengths[2:])) > _PAIR_ASYMMETRY:
                continue
            if not all(_limb_like(t, top, x) for (x, top) in ((p, l1), (q, l1), (r, l2), (s, l2))):
                continue
            total = sum(lengths)
            if best is None or total > best[0] + 1e-9:
                best = (total, (p, q, l1), (r, s, l2))
    if best is None:
        raise MappingError("not a humanoid: no two mirrored pairs of limbs (legs and arms) found",
                           list(REQUIRED))
    _, (p, q, l1), (r, s, l2) = best
    z1, z2 = t.world_heads[l1, 2], t.world_heads[l2, 2]
    lin = t.linear
    z_scale = t.scale * float(np.linalg.norm(lin[2]))  # world Z per armature unit, roughly
    if abs(z1 - z2) > 0.05 * z_scale:
        arms_first = z1 > z2
    else:
        arms_first = t.depth[l1] >= t.depth[l2]
    return ((p, q), (r, s)) if arms_first else ((r, s), (p, q))


def _head_index(t: _Tree, hpath: list[int]) -> int:
    """Index in ``hpath`` (the chest's child up to the head's farthest leaf) of the head bone (step 4).

    A bone named ``head`` (``Head``, ``CC_Base_Head``, ``mixamorig:Head``); else the bone where the
    head's own subtree spreads (face, jaw and eye bones), going back over helper bones that sit at the
    same joint (Rigify's ``face`` under ``spine.006``); else the chain's last bone, or its parent when
    that last bone is an end marker (``HeadTop_End``, ``Head_Nub``).
    """
    names = t.skel.names
    for k, b in enumerate(hpath):
        if _is_head_name(names[b]):
            return k
    for k, b in enumerate(hpath):
        if len(t.children[b]) >= 2:
            while k > 0 and t.seg[hpath[k]] <= 1e-3 * t.scale:
                k -= 1
            return k
    last = len(hpath) - 1
    if last > 0 and {"end", "top", "nub", "tip", "site"} & {w.lower() for w in _tokens(names[hpath[last]])}:
        return last - 1
    return last


def _arm_chain(t: _Tree, chest: int, tip: int) -> dict[str, list[int]]:
    """Clavicle/shoulder/elbow/wrist bones of one arm (module docstring, step 6)."""
    path = t.path(chest, tip)
    start = path[0]
    length = t.geodesic(chest, tip) + t.ext[tip]
    tip_pt = t.end_point(tip)
    near = [lf for lf in t.leaves_under(start)
            if np.linalg.norm(t.end_point(lf) - tip_pt) <= _HAND_RADIUS * length]
    wrist = t.lca(*near) if near else tip
    if wrist is None or wrist not in path:
        wrist = tip
    w = path.index(wrist)
    seg = t.segments(path)
    upto = float(seg[:w].sum())
    long_ = [k for k in range(w) if seg[k] > _ARM_LONG * upto]
    out: dict[str, list[int]] = {}
    if len(long_) < 2:
        return {"wrist": [wrist]} if long_ else {}
    e, s = long_[-1], long_[-2]
    out["shoulder"] = path[s:e]
    out["elbow"] = path[e:w]
    out["wrist"] = [wrist]
    before = [k for k in range(s) if seg[k] > _OFFSET_MIN * length]
    if before:
        out["clavicle"] = path[before[0]:s]
    return out


def _leg_chain(t: _Tree, pelvis: int, tip: int) -> dict[str, list[int]]:
    """Hip/knee/ankle/toe bones of one leg (module docstring, step 5)."""
    path = t.path(pelvis, tip)
    seg = t.segments(path)
    if len(path) < 3:
        return {}
    i1, i2 = sorted(np.argsort(-seg, kind="stable")[:2].tolist())
    out: dict[str, list[int]] = {"hip": path[i1:i2]}
    if i2 + 1 >= len(path):
        return out
    out["knee"] = path[i2:i2 + 1]
    ankle = path[i2 + 1]
    out["ankle"] = [ankle]
    length = t.geodesic(pelvis, tip) + t.ext[tip]
    toes = [c for c in t.children[ankle]
            if t.seg[c] > _OFFSET_MIN * length and not _is_heel_name(t.skel.names[c])]
    if toes:
        out["toe"] = [max(toes, key=lambda c: t.seg[c] + t.reach[c])]
    return out


def _facing_left(t: _Tree, up: np.ndarray, legs: list[dict[str, list[int]]]) -> np.ndarray | None:
    """The character's left (up x forward) from the feet, or None if the feet give no clear forward."""
    fwd = np.zeros(3)
    foot_len = 0.0
    for leg in legs:
        if "ankle" not in leg:
            continue
        a = leg["ankle"][0]
        v = t.end_point(int(t.tip[a])) - t.heads[a]
        fwd += v
        foot_len += float(np.linalg.norm(v))
    horiz = fwd - up * float(fwd @ up)
    if foot_len <= 0 or np.linalg.norm(horiz) < 0.3 * foot_len:
        return None
    left = np.cross(up, horiz)
    return left / np.linalg.norm(left)


def _limb_side(t: _Tree, bones_a: list[int], bones_b: list[int], left_dir: np.ndarray | None,
               length: float) -> bool:
    """True if limb A is the left one (module docstring, step 7: names, feet, +X; how ties break)."""

    def name_side(bones: list[int]) -> str | None:
        votes = [side_of(t.skel.names[b]) for b in bones]
        nl, nr = votes.count("l"), votes.count("r")
        return "l" if nl > nr else "r" if nr > nl else None

    sa, sb = name_side(bones_a), name_side(bones_b)
    names = None
    if sa != sb and (sa, sb) != (None, None):
        names = sa == "l" if sa is not None else sb == "r"
    delta = t.heads[bones_a].mean(axis=0) - t.heads[bones_b].mean(axis=0)
    clear = _SIDE_CLEAR * length
    xconv = bool(delta[0] > 0) if abs(delta[0]) > clear else None
    feet = None
    if left_dir is not None and abs(float(delta @ left_dir)) > clear:
        feet = float(delta @ left_dir) > 0
    if names is not None:
        if feet is not None and xconv is not None and feet == xconv and feet != names:
            return feet
        return names
    if feet is not None:
        return feet
    return bool(xconv) if xconv is not None else True


#: :func:`auto_map`'s recent results, by :func:`.skeleton.contents_key`: a bake checks the rig's map before it
#: reads the clip and again while reading it, and a re-bake maps the same armature again.
_AUTO_MAPS: dict[tuple, RoleMap] = {}
_AUTO_MAPS_MAX = 8


def auto_map(skel: Skeleton) -> RoleMap:
    """Map a humanoid armature's bones onto the paper's roles (Section III-B, Fig. 3), no user input.

    Returns the role map: role -> [own bone, extra bones up to the next role].  Optional roles the rig
    lacks (waist, neck, clavicles, toes) are absent.  Raises :class:`MappingError` naming the required
    roles it cannot find (a non-humanoid armature, a quadruped, a single chain).  The method, and how
    left and right are told apart when names and geometry disagree, is in the module docstring.  The
    result depends on the skeleton alone: a skeleton equal in every field to a recent one gets (a copy
    of) the map found for it.
    """
    key = contents_key(skel)
    hit = _AUTO_MAPS.get(key)
    if hit is None:
        hit = remember(_AUTO_MAPS, key, _auto_map(skel), _AUTO_MAPS_MAX)
    return {role: list(bones) for role, bones in hit.items()}


def _auto_map(skel: Skeleton) -> RoleMap:
    """:func:`auto_map` computed."""
    if len(skel) == 0:
        raise MappingError("the armature has no bones", list(REQUIRED))
    t = _Tree(skel)
    (arm_a, arm_b), (leg_a, leg_b) = _find_limbs(t)
    chest = t.lca(arm_a, arm_b)
    pelvis = t.lca(chest, leg_a, leg_b)
    if pelvis is None or pelvis == chest:
        raise MappingError("arms and legs do not hang from a spine", list(REQUIRED))
    legs = [_leg_chain(t, pelvis, leg_a), _leg_chain(t, pelvis, leg_b)]

    # Step 3: humanoid, not quadruped.
    trunk = t.heads[chest] - t.heads[pelvis]
    trunk_len = float(np.linalg.norm(trunk))
    up = trunk / max(trunk_len, 1e-12)
    world_trunk = t.linear @ trunk
    upright = world_trunk[2] > _UPRIGHT_COS * np.linalg.norm(world_trunk)
    if not upright:
        cos_legs = []
        for leg in legs:
            if "hip" in leg and "ankle" in leg:
                v = t.heads[leg["ankle"][0]] - t.heads[leg["hip"][0]]
                cos_legs.append(abs(float(v @ up)) / max(float(np.linalg.norm(v)), 1e-12))
        upright = bool(cos_legs) and min(cos_legs) > _UPRIGHT_COS
    if not upright:
        ang = np.degrees(np.arccos(np.clip(world_trunk[2] / max(np.linalg.norm(world_trunk), 1e-12), -1, 1)))
        raise MappingError(
            f"not a humanoid: the trunk is {ang:.0f} deg from vertical and the legs hang across it "
            "(a quadruped?), so its front limbs are not arms", list(_ARM_ROLES))

    out: dict[str, list[int]] = {"pelvis": [pelvis]}
    spine = t.path(pelvis, chest)
    nw = len(spine) // 2 if len(spine) >= 2 else 0
    if nw:
        out["waist"] = spine[:nw]
    out["back"] = spine[nw:]

    # Head chain: the chest's child, not an arm, reaching farthest.
    heads = [c for c in t.children[chest] if not (t.is_ancestor(c, arm_a) or t.is_ancestor(c, arm_b))]
    if heads:
        hc = max(heads, key=lambda c: t.seg[c] + t.reach[c])
        hpath = t.path(chest, int(t.tip[hc]))
        h = _head_index(t, hpath)
        if h > 0:
            out["neck"] = hpath[:h]
        out["head"] = [hpath[h]]

    left_dir = _facing_left(t, up, legs)
    hips = t.lca(leg_a, leg_b)  # the pelvis, or an offset bone below it shared by both legs (CC_Base)
    leg_len = t.geodesic(pelvis, leg_a)
    arms = [_arm_chain(t, chest, arm_a), _arm_chain(t, chest, arm_b)]
    arm_len = t.geodesic(chest, arm_a)
    limbs = ((legs, hips, leg_a, leg_b, leg_len), (arms, chest, arm_a, arm_b, arm_len))
    for pair, base, a, b, length in limbs:
        a_left = _limb_side(t, t.path(base, a), t.path(base, b), left_dir, length)
        for limb, is_left in ((pair[0], a_left), (pair[1], not a_left)):
            for part, bones in limb.items():
                out[part + ("_l" if is_left else "_r")] = bones

    role_map: RoleMap = {r: [skel.names[b] for b in out[r]] for r in ROLES if out.get(r)}
    missing = missing_roles(skel, role_map)
    if missing:
        raise MappingError(f"cannot map the rig: missing roles {', '.join(missing)}", missing)
    check_map(skel, role_map)
    return role_map


# ------------------------------------------------------------------------------------------ checking


def missing_roles(skel: Skeleton, role_map: RoleMap) -> list[str]:
    """Roles that make ``role_map`` unusable on ``skel`` (Section III-B), in :data:`~.roles.ROLES` order.

    A role is listed if it is required and absent (or mapped to no bone), or if it names a bone that
    ``skel`` does not have (optional roles too: a stale name is as bad as a missing one).
    """
    names = set(skel.names)
    out = []
    for r in ROLES:
        bones = role_map.get(r) or []
        if (r in REQUIRED and not bones) or any(b not in names for b in bones):
            out.append(r)
    return out


def check_map(skel: Skeleton, role_map: RoleMap) -> None:
    """Raise :class:`MappingError` if ``role_map`` cannot drive the paper's skeleton (Section III-B).

    Checks, in order: unknown role names; missing required roles or bones not in ``skel``
    (:func:`missing_roles`); a bone used twice; each role's bones in parent-child order (own bone
    first, every extra the child of the bone before it); and each role's own bone below the own bone of
    its nearest mapped parent role in the paper's hierarchy (Fig. 3: a knee below its hip, a clavicle
    below the back), which catches swapped or cross-wired roles.
    """
    unknown = sorted(set(role_map) - set(ROLES))
    if unknown:
        raise MappingError(f"unknown roles {', '.join(unknown)}; the roles are {', '.join(ROLES)}")
    missing = missing_roles(skel, role_map)
    if missing:
        names = set(skel.names)
        bad = sorted({b for r in missing for b in role_map.get(r) or [] if b not in names})
        detail = f" (no bones named {', '.join(map(repr, bad))} in the armature)" if bad else ""
        raise MappingError(f"missing roles {', '.join(missing)}{detail}", missing)
    seen: dict[str, str] = {}
    for r in ROLES:
        for b in role_map.get(r) or []:
            if b in seen:
                where = f"roles {seen[b]} and {r}" if seen[b] != r else f"role {r} twice"
                raise MappingError(f"bone {b!r} is used by {where}")
            seen[b] = r
    for r in ROLES:
        bones = role_map.get(r) or []
        for up_bone, down_bone in zip(bones, bones[1:], strict=False):
            p = int(skel.parents[skel.index(down_bone)])
            if p < 0 or skel.names[p] != up_bone:
                raise MappingError(
                    f"role {r}: bones {bones} are not a parent-child chain ({down_bone!r} is not a child "
                    f"of {up_bone!r})")
    for r in ROLES:
        bones = role_map.get(r)
        if not bones:
            continue
        pr = ROLE_PARENT[r]
        while pr is not None and not role_map.get(pr):
            pr = ROLE_PARENT[pr]
        if pr is None:
            continue
        own, above = skel.index(bones[0]), skel.index(role_map[pr][0])
        if above not in skel.ancestors(own):
            raise MappingError(f"role {r} ({bones[0]!r}) is not below role {pr} ({role_map[pr][0]!r})")


__all__ = ["MappingError", "auto_map", "check_map", "missing_roles", "side_of"]
