"""One frame's pose as world points moved by joint rotations and IK chains (Sections III-B, III-C, IV).

The rules (:mod:`.rules`) and the balance search (:mod:`.balance`) change a handful of joints: the
pelvis position, rotations of the pelvis, waist, back, neck, head and clavicles, and the arms and legs
as two-bone IK chains.  Evaluating a candidate pose by full forward kinematics over every bone would be
needlessly slow, so a :class:`PointRig` keeps the world positions of the points that matter (the heads
of the mapped bones, plus attached points such as the head top, hand ends, toe tips and foot contact
points) and moves them rigidly:

* a rotation at a joint turns every point carried by that bone or its descendants about the joint's head;
* a blocking arm is re-solved by two-bone IK from the (moved) shoulder to its wrist target with an elbow
  swivel; its hand points follow the forearm rigidly;
* the legs are two IK chains from the (moved) hips to the ankles, which stay where they are, so the feet
  do not move (Section IV).

Everything is batched over a leading axis ``K`` of candidate poses.  :meth:`PointRig.to_pose_matrices`
turns the chosen candidate back into armature-space bone matrices for writing keys.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .fk import channels_from_pose_matrices
from .ik import DEFAULT_POLE, two_bone_ik
from .roles import RoleMap
from .skeleton import PoseChannels, Skeleton
from .vec import affine_inverse, cross3, det3, inverse3

SIDES: tuple[str, ...] = ("l", "r")


def rotvec_matrices(rv: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotation matrices of (K, 3) rotation vectors (Rodrigues), exact and NaN-free at zero."""
    rv = np.atleast_2d(np.asarray(rv, float))
    theta = np.linalg.norm(rv, axis=1)
    small = theta < 1e-12
    k = np.where(small[:, None], 0.0, rv / np.where(small, 1.0, theta)[:, None])
    kx, ky, kz = k[:, 0], k[:, 1], k[:, 2]
    zero = np.zeros_like(kx)
    km = np.stack([np.stack([zero, -kz, ky], 1), np.stack([kz, zero, -kx], 1),
                   np.stack([-ky, kx, zero], 1)], 1)
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    eye = np.broadcast_to(np.eye(3), km.shape)
    return eye + s * km + (1.0 - c) * (km @ km)


_EYE3 = np.eye(3)
#: ``a @ CROSS_ROWS`` is the flattened cross-product matrix ``[a]x`` of each row ``a``.
CROSS_ROWS = np.array([[0, 0, 0, 0, 0, -1, 0, 1, 0], [0, 0, 1, 0, 0, 0, -1, 0, 0],
                       [0, -1, 0, 1, 0, 0, 0, 0, 0]], float)


def shortest_arc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotations turning directions ``a`` onto ``b`` (rows), the identity for degenerate rows.

    ``R = c I + [v]x + v v^T / (1 + c)`` with ``v = a x b`` and ``c = a . b`` for unit vectors; exactly
    opposite directions turn by pi about an axis perpendicular to ``a``.
    """
    a = np.atleast_2d(np.asarray(a, float))
    b = np.atleast_2d(np.asarray(b, float))
    na = np.sqrt(np.einsum("ki,ki->k", a, a))
    nb = np.sqrt(np.einsum("ki,ki->k", b, b))
    degenerate = min(na.min(), nb.min()) <= 1e-12
    if degenerate:
        ok = (na > 1e-12) & (nb > 1e-12)
        a = np.where(ok[:, None], a / np.maximum(na, 1e-300)[:, None], [1.0, 0.0, 0.0])
        b = np.where(ok[:, None], b / np.maximum(nb, 1e-300)[:, None], [1.0, 0.0, 0.0])
    else:
        a = a / na[:, None]
        b = b / nb[:, None]
    c = np.einsum("ki,ki->k", a, b)
    opposite = c < -1.0 + 1e-9
    v = ((a @ CROSS_ROWS).reshape(-1, 3, 3) @ b[:, :, None])[:, :, 0]
    out = (v * (1.0 / np.where(opposite, 1.0, 1.0 + c))[:, None])[:, :, None] * v[:, None, :]
    out += (v @ CROSS_ROWS).reshape(-1, 3, 3)
    out += c[:, None, None] * _EYE3
    if opposite.any():
        alt = cross3(a[opposite], [0.0, 0.0, 1.0])
        bad = np.linalg.norm(alt, axis=1) < 1e-6
        alt[bad] = cross3(a[opposite][bad], [0.0, 1.0, 0.0])
        alt /= np.linalg.norm(alt, axis=1, keepdims=True)
        out[opposite] = rotvec_matrices(alt * np.pi)
    return out


def nearest_rotations(m: np.ndarray) -> np.ndarray:
    """The nearest rotation to each 3x3 matrix (polar decomposition through the SVD)."""
    u, _, vt = np.linalg.svd(m)
    r = u @ vt
    flip = det3(r) < 0
    if np.any(flip):
        u[flip, :, -1] *= -1
        r = u @ vt
    return r


@dataclass
class PoseState:
    """A batch of ``K`` evaluated candidate poses.

    Attributes:
        points: (K, N, 3) world positions of the rig's points.
        deltas: (K, P, 3, 3) world rotation each bone of :attr:`PointRig.bones` turned by (slot order).
        reached: chain key ('arm_l', 'leg_r', ...) -> (K,) bool, whether the IK chain met its target.
    """

    points: np.ndarray
    deltas: np.ndarray
    reached: dict[str, np.ndarray]


class PointRig:
    """A rig's points on one frame and the ways the rules and balance may move them.

    Args:
        skel: the skeleton.
        role_map: role -> bones (own bone first, then extra bones sharing its rotation).
        world: (B, 4, 4) world matrices of every bone on this frame.
        attached: name -> (owner bone index, (3,) world position) of extra points carried rigidly by a
            bone: head top, hand ends, toe tips, foot contact points, ...
    """

    def __init__(self, skel: Skeleton, role_map: RoleMap, world: np.ndarray,
                 attached: dict[str, tuple[int, np.ndarray]]) -> None:
        self.skel = skel
        self.role_map = role_map
        world = np.asarray(world, float)
        #: (F, B, 4, 4) the frames this rig stands for (F = 1 for a single pose); ``world`` is the first.
        self.worlds = world[None] if world.ndim == 3 else world
        self.world = self.worlds[0]
        # The rig's structure depends only on the skeleton, the role map and which bones carry the
        # attached points: built once per skeleton and shared by every frame's rig.
        cache = skel.__dict__.setdefault("_point_rig_structure", {})
        key = (tuple((r, tuple(b)) for r, b in role_map.items()),
               tuple((n, int(o)) for n, (o, _) in attached.items()))
        struct = cache.get(key)
        if struct is None:
            struct = cache[key] = self._structure(skel, role_map, attached)
        self.__dict__.update(struct)
        nf = len(self.worlds)
        heads = self.worlds[:, :, :3, 3][:, self.bones]
        if attached:
            extra = np.stack([np.broadcast_to(np.asarray(p, float), (nf, 3)) for _, p in attached.values()],
                             axis=1)
            heads = np.concatenate([heads, extra], axis=1)
        #: (F, N, 3) the points on every frame; :attr:`positions` (N, 3) on the first.
        self.frame_positions = heads[:, self._entry_order]
        self.positions = self.frame_positions[0]
        self.arm_lengths = {s: self._lengths(self.arm[s]) for s in SIDES}
        self.leg_lengths = {s: self._lengths(self.leg[s]) for s in SIDES}

    def _structure(self, skel: Skeleton, role_map: RoleMap, attached: dict[str, tuple[int, np.ndarray]]
                   ) -> dict:
        """The frame-independent part of the rig: bones, points, slices, joints, chains (read-only)."""
        chain = sorted({skel.index(b) for bones in role_map.values() for b in bones})
        with_anc = set(chain)
        for b in chain:
            with_anc.update(skel.ancestors(b))
        # Bones in depth-first pre-order, so that every subtree is a contiguous run of bones; points are
        # grouped by the bone that carries them in the same order, so that everything a rotation moves
        # is one slice (fast views instead of gathers).
        kids: dict[int, list[int]] = {b: [] for b in with_anc}
        roots = []
        for b in sorted(with_anc):
            p = int(skel.parents[b])
            (kids[p] if p in with_anc else roots).append(b)
        order: list[int] = []
        stack = list(reversed(roots))
        while stack:
            b = stack.pop()
            order.append(b)
            stack.extend(reversed(kids[b]))
        self.bones = order
        self.slot = {b: i for i, b in enumerate(self.bones)}
        entries = []  # (owner rank, name, owner, position in the unsorted list: bone heads, then attached)
        for b in self.bones:
            owner = int(skel.parents[b]) if int(skel.parents[b]) in self.slot else -1
            entries.append((owner, f"head:{skel.names[b]}", len(entries)))
        for name, (owner, _p) in attached.items():
            entries.append((int(owner), name, len(entries)))
        rank = {-1: -1, **self.slot}
        entries.sort(key=lambda e: rank[e[0]])  # stable: heads before attached points of the same owner
        self._entry_order = np.array([e[2] for e in entries], int)
        self.names = [e[1] for e in entries]
        self.index = {n: i for i, n in enumerate(self.names)}
        self.owner = np.array([e[0] for e in entries], int)
        self._desc = {b: self._descendants(b) for b in self.bones}
        owner_rank = np.array([rank[o] for o in self.owner])
        self.moved: dict[int, slice] = {}
        self.sub: dict[int, slice] = {}
        for b in self.bones:
            last = max(self.slot[d] for d in self._desc[b])
            first = self.slot[b]
            self.sub[b] = slice(first, last + 1)
            inside = np.flatnonzero((owner_rank >= first) & (owner_rank <= last))
            self.moved[b] = slice(int(inside[0]), int(inside[-1]) + 1) if len(inside) else slice(0, 0)
        # Rotation joints: role -> [(bone, fraction)] with extra bones sharing in proportion to length.
        lengths = skel.lengths
        self.joints: dict[str, list[tuple[int, float]]] = {}
        for role, bones in role_map.items():
            idx = [skel.index(b) for b in bones]
            w = np.array([max(lengths[i], 0.0) for i in idx])
            w = w / w.sum() if w.sum() > 0 else np.full(len(idx), 1.0 / len(idx))
            self.joints[role] = list(zip(idx, w.tolist(), strict=True))
        self.arm = {s: self._chain(("shoulder_" + s, "elbow_" + s, "wrist_" + s)) for s in SIDES}
        self.leg = {s: self._chain(("hip_" + s, "knee_" + s, "ankle_" + s)) for s in SIDES}
        # Points the fixed feet carry: the ankle's head and everything the ankle bone carries.
        self._head_index = {b: self.index[f"head:{skel.names[b]}"] for b in self.bones}
        self.foot_mask = {s: np.union1d(np.arange(len(self.names))[self.moved[self.leg[s][2]]],
                                        [self.head_point(self.leg[s][2])]) for s in SIDES}
        for arr in (self._entry_order, self.owner, *self.foot_mask.values()):
            arr.flags.writeable = False
        return {k: self.__dict__[k] for k in ("bones", "slot", "_entry_order", "names", "index", "owner",
                                              "_desc", "moved", "sub", "joints", "arm", "leg", "_head_index",
                                              "foot_mask")}

    # ----------------------------------------------------------------------------------------------
    def _descendants(self, b: int) -> set[int]:
        """``b`` and its descendants among the rig's bones."""
        out = {b}
        for j in self.bones[self.slot[b] + 1:]:
            if int(self.skel.parents[j]) in out:
                out.add(j)
            else:
                break
        return out

    def _chain(self, roles: tuple[str, str, str]) -> tuple[int, int, int]:
        return tuple(self.skel.index(self.role_map[r][0]) for r in roles)  # type: ignore[return-value]

    def _lengths(self, chain: tuple[int, int, int]) -> tuple[float, float]:
        a, b, c = (self.positions[self.head_point(i)] for i in chain)
        return float(np.linalg.norm(b - a)), float(np.linalg.norm(c - b))

    def head_point(self, bone: int) -> int:
        """Index of the point at bone ``bone``'s head."""
        try:
            return self._head_index[bone]
        except (AttributeError, KeyError):
            if not hasattr(self, "_head_index"):
                self._head_index = {}
            i = self._head_index[bone] = self.index[f"head:{self.skel.names[bone]}"]
            return i

    def role_point(self, role: str) -> int:
        """Index of the point at the head of the bone playing ``role``."""
        return self.head_point(self.skel.index(self.role_map[role][0]))

    def point(self, name: str) -> int:
        return self.index[name]

    # ----------------------------------------------------------------------------------------------
    def evaluate(self, k: int, pelvis_offset: np.ndarray | None = None,
                 rotations: list[tuple[str, np.ndarray]] | None = None,
                 wrist_targets: dict[str, np.ndarray] | Callable | None = None,
                 swivels: dict[str, np.ndarray] | None = None,
                 arm_poles: dict[str, np.ndarray] | None = None,
                 fix_feet: bool = True, ankle_targets: dict[str, np.ndarray] | None = None,
                 elbow_flex: dict[str, np.ndarray] | None = None, outward: bool = True,
                 keep_reach: bool = False, leg_poles: dict[str, np.ndarray] | None = None,
                 track: np.ndarray | None = None) -> PoseState:
        """Move the points of ``k`` candidates (Sections III-C and IV).

        Args:
            k: batch size.
            pelvis_offset: (K, 3) world translation of the whole body except the fixed feet.
            rotations: ordered steps (role, (K, 3) world rotation vector), applied one after the other
                about the role's joint (the rules' order: all of Lean Away, then Turn Away, then Recoil),
                each split over the role's bones in proportion to their length.
            wrist_targets: side -> (K, 3) world wrist targets for arms re-solved by IK, or a callable
                ``f(points) -> (targets, swivels)`` called on the points after the rotations (Block
                places the hands relative to the pose the other rules produced).
            swivels: side -> (K,) elbow swivel (radians, 0 = the plane of ``arm_poles``, default elbow down;
                positive turns the elbow outward, away from the body, on both sides).
            fix_feet: keep the ankles and everything below them where they are and re-solve the legs.
            ankle_targets: side -> (K, 3) new ankle positions (planting a foot, Section III-B); the foot
                moves rigidly with its ankle.
            elbow_flex: side -> (K,) extra elbow flexion (radians) about the elbow's hinge axis (startle).
            outward: swivels are "outward positive" on both sides (Block); False takes them as measured by
                :func:`.ik.swivel_angle` about the shoulder-to-wrist axis (synthesis interpolates those).
            keep_reach: lower the body (the feet too; the leg chains put them back) where a leg could not
                reach its ankle, so the feet stay exactly where they are (Section IV's fixed feet).
            leg_poles: side -> (K, 3) the direction each knee points to off its hip-ankle line (default:
                where it points now).
            track: slots (of :attr:`bones`) whose world rotation deltas to keep, in that order, in the
                returned state (default: every bone's; the balance search only needs the torso's).
        """
        base = self.frame_positions
        if len(base) not in (1, k):
            raise ValueError(f"a rig of {len(base)} frames evaluates {len(base)} candidates, not {k}")
        base = np.broadcast_to(base, (k,) + base.shape[1:])
        pts = base.copy()
        subs = self.sub if track is None else self._tracked(tuple(int(t) for t in track))
        n_tracked = len(self.bones) if track is None else len(track)
        deltas = np.broadcast_to(np.eye(3), (k, n_tracked, 3, 3)).copy()
        reached: dict[str, np.ndarray] = {}
        if pelvis_offset is not None:
            pts += np.asarray(pelvis_offset, float).reshape(k, 1, 3)
        # Every joint rotation of every step, converted in one batch, then applied in order.
        steps = [(bone, np.broadcast_to(np.asarray(rotvec, float), (k, 3)) * frac)
                 for role, rotvec in rotations or () if role in self.joints
                 for bone, frac in self.joints[role]]
        if steps:
            mats = rotvec_matrices(np.concatenate([rv for _, rv in steps])).reshape(len(steps), k, 3, 3)
            for (bone, _), rot in zip(steps, mats, strict=True):
                c = pts[:, self.head_point(bone)].copy()
                self._turn(pts, deltas, bone, rot, c, c, subs)
        if elbow_flex:
            for side, ang in elbow_flex.items():
                sh, el, wr = self.arm[side]
                s, e, w = (pts[:, self.head_point(i)] for i in (sh, el, wr))
                axis = cross3(e - s, w - e)
                nrm = np.linalg.norm(axis, axis=1, keepdims=True)
                fallback = cross3(e - s, [0.0, 0.0, 1.0])
                axis = np.where(nrm > 1e-9, axis / np.maximum(nrm, 1e-300), fallback)
                axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-300)
                c = e.copy()
                flex = rotvec_matrices(axis * np.asarray(ang, float).reshape(k, 1))
                self._turn(pts, deltas, el, flex, c, c, subs)
        if fix_feet and keep_reach:
            self._keep_legs_in_reach(pts, base, ankle_targets)
        if callable(wrist_targets):
            wrist_targets, swivels = wrist_targets(pts)
        chains = []
        for side, target in (wrist_targets or {}).items():
            chains.append(("arm_" + side, self.arm[side], np.broadcast_to(target, (k, 3)),
                           None if arm_poles is None else arm_poles.get(side),
                           None if swivels is None else swivels.get(side)))
        if fix_feet or ankle_targets:
            for side in SIDES:
                target = base[:, self.head_point(self.leg[side][2])]
                if ankle_targets and side in ankle_targets:
                    target = ankle_targets[side]
                pole = None if leg_poles is None else leg_poles.get(side)
                chains.append(("leg_" + side, self.leg[side], np.broadcast_to(target, (k, 3)), pole, None))
        if chains:
            self._solve_chains(pts, deltas, reached, chains, base, outward, subs)
        return PoseState(points=pts, deltas=deltas, reached=reached)

    def _keep_legs_in_reach(self, pts: np.ndarray, base: np.ndarray,
                            ankle_targets: dict[str, np.ndarray] | None) -> None:
        """Lower the body just enough that both legs reach their ankles (99.9% of length)."""
        drop = np.zeros(len(pts))
        for side in SIDES:
            hip = pts[:, self.head_point(self.leg[side][0])]
            ankle = base[:, self.head_point(self.leg[side][2])]
            if ankle_targets and side in ankle_targets:
                ankle = np.broadcast_to(ankle_targets[side], hip.shape)
            reach = 0.999 * sum(self.leg_lengths[side])
            d = hip - ankle
            horiz2 = d[:, 0] ** 2 + d[:, 1] ** 2
            top = ankle[:, 2] + np.sqrt(np.maximum(reach * reach - horiz2, 0.0))
            drop = np.maximum(drop, d[:, 2] + ankle[:, 2] - top)
        if np.any(drop > 0):
            # Everything drops, the feet too: the leg chains then put each foot back on its ankle target
            # (a foot left behind would skew the shin's old direction, and with it the ankle's channels).
            pts[:, :, 2] -= drop[:, None]

    def _tracked(self, track: tuple[int, ...]) -> dict[int, np.ndarray]:
        """Bone -> positions in ``track`` of the tracked slots in its subtree (cached per ``track``)."""
        cache = self.__dict__.setdefault("_tracked_cache", {})
        hit = cache.get(track)
        if hit is None:
            pos = np.arange(len(track))
            tr = np.array(track, int)
            hit = cache[track] = {b: pos[(tr >= sl.start) & (tr < sl.stop)] for b, sl in self.sub.items()}
        return hit

    def _turn(self, pts: np.ndarray, deltas: np.ndarray, bone: int, rot: np.ndarray,
              centre_old: np.ndarray, centre_new: np.ndarray, subs: dict | None = None) -> None:
        """Turn what bone ``bone`` carries by ``rot`` about ``centre_old``, then move it to ``centre_new``."""
        m = self.moved[bone]
        local = pts[:, m] - centre_old[:, None, :]
        pts[:, m] = local @ np.ascontiguousarray(rot.transpose(0, 2, 1)) + centre_new[:, None, :]
        sub = (self.sub if subs is None else subs)[bone]
        if not isinstance(sub, slice) and len(sub) == 0:
            return
        deltas[:, sub] = rot[:, None] @ deltas[:, sub]

    def _solve_chains(self, pts: np.ndarray, deltas: np.ndarray, reached: dict[str, np.ndarray],
                      chains: list, base: np.ndarray, outward: bool = True, subs: dict | None = None) -> None:
        """Re-solve arm and leg chains by two-bone IK in one batch (Sections III-C-4, IV, V-A).

        Arms: elbow swivel from ``pole`` (default elbow down), positive outward on both sides; the hand
        follows the forearm.  Legs: the knee stays in its current plane and the foot keeps its
        orientation at its (new) ankle position.
        """
        k = pts.shape[0]
        roots, mids, ends, targets, poles, sw, l1, l2 = [], [], [], [], [], [], [], []
        for key, (b0, b1, b2), target, pole, swivel in chains:
            r, m, e = (pts[:, self.head_point(b)] for b in (b0, b1, b2))
            lengths = self.arm_lengths[key[-1]] if key.startswith("arm") else self.leg_lengths[key[-1]]
            if key.startswith("arm"):
                p = np.broadcast_to(DEFAULT_POLE if pole is None else pole, (k, 3))
                # "Outward" must mean away from the body on both sides: flip the sign where needed.
                centre = pts[:, self.role_point("back")] if "back" in self.role_map else pts[:, 0]
                out_dir = cross3(target - r, p)
                sign = np.where(np.sum(out_dir * (r - centre), axis=1) >= 0, 1.0, -1.0) if outward else 1.0
                sw.append(sign * (0.0 if swivel is None else np.broadcast_to(swivel, (k,))))
            else:
                axis = target - r
                axis = axis / np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-300)
                off = (m - r) - np.sum((m - r) * axis, axis=1, keepdims=True) * axis
                p = off if pole is None else np.broadcast_to(pole, (k, 3))
                sw.append(np.zeros(k))
            roots.append(r)
            mids.append(m)
            ends.append(e)
            targets.append(target)
            poles.append(p)
            l1.append(np.full(k, lengths[0]))
            l2.append(np.full(k, lengths[1]))
        cat = np.concatenate
        r, m_old, e_old = cat(roots), cat(mids), cat(ends)
        mid, end, ok = two_bone_ik(r, cat(l1), cat(l2), cat(targets), pole=cat(poles), swivel=cat(sw))
        a1 = shortest_arc(m_old - r, mid - r)
        e1 = r + np.einsum("kij,kj->ki", a1, e_old - r)
        a2 = shortest_arc(e1 - mid, end - mid)
        for j, (key, (b0, b1, b2), _t, _p, _s) in enumerate(chains):
            rows = slice(j * k, (j + 1) * k)
            reached[key] = ok[rows]
            self._turn(pts, deltas, b0, a1[rows], r[rows], r[rows], subs)
            self._turn(pts, deltas, b1, a2[rows], mid[rows], mid[rows], subs)
            if key.startswith("leg"):
                # The foot keeps its origination orientation and sits at its (reached) ankle position.
                mask = self.foot_mask[key[-1]]
                deltas[:, (self.sub if subs is None else subs)[b2]] = np.eye(3)
                a0 = base[:, self.head_point(b2)]
                pts[:, mask] = base[:, mask] + (end[rows] - a0)[:, None, :]

    def points_dict(self, state: PoseState, i: int | None = None) -> dict[str, np.ndarray]:
        """Role joint positions and attached points of ``state`` as a dict (K, 3) (or (3,) for ``i``)."""
        out = {}
        for role, bones in self.role_map.items():
            out[role] = state.points[:, self.head_point(self.skel.index(bones[0]))]
        for name, j in self.index.items():
            if not name.startswith("head:"):
                out[name] = state.points[:, j]
        if i is not None:
            out = {k: v[i] for k, v in out.items()}
        return out

    def to_channels(self, state: PoseState, channels: PoseChannels, i: int | None = 0) -> PoseChannels:
        """Local channels of candidate ``i`` (or of every candidate, ``i=None``), ready to key.

        Inverse FK of the moved bones: bones in the point set get their new world orientation (their
        delta times their old one) and their new head, and :func:`.fk.channels_from_pose_matrices` turns
        that into channels; every other bone (fingers, twist and face bones) keeps its channels from
        ``channels`` (the frame's own: one frame, or one per candidate for a multi-frame rig) and so
        follows its parent.  With a non-uniformly scaled armature object the world deltas are taken to
        armature space and orthonormalised (the nearest rotation).
        """
        skel = self.skel
        fixed = self.__dict__.get("_to_channels_fixed")
        if fixed is None:
            # What does not depend on the candidates, once per rig: the armature object's inverse, the
            # moved bones' old orientations in armature space and their head points.
            obj = skel.object_matrix
            obj_inv = affine_inverse(obj)
            gram = obj[:3, :3].T @ obj[:3, :3]
            bones = np.array(self.bones, int)
            identity = bool(np.array_equal(obj, np.eye(4)))
            old_rot = self.worlds[:, bones, :3, :3]
            fixed = self._to_channels_fixed = {
                "obj3": obj[:3, :3], "obj_inv": obj_inv, "identity": identity,
                "uniform": bool(np.allclose(gram, np.eye(3) * gram[0, 0], rtol=1e-9, atol=1e-12)),
                "bones": bones, "old_arm": old_rot if identity else obj_inv[:3, :3] @ old_rot,
                "heads": np.array([self.head_point(b) for b in self.bones], int)}
        obj3, obj_inv, bones = fixed["obj3"], fixed["obj_inv"], fixed["bones"]
        rows = np.arange(len(state.points)) if i is None else np.array([i])
        f = len(rows)
        old_rot = fixed["old_arm"] if len(self.worlds) == len(state.points) else fixed["old_arm"][[0]]
        old_rot = np.broadcast_to(old_rot, (len(state.points),) + old_rot.shape[1:])[rows]
        if fixed["identity"]:
            arm_deltas = state.deltas[rows]                 # the usual armature: world = armature space
        else:
            arm_deltas = inverse3(obj3) @ state.deltas[rows] @ obj3
            if not fixed["uniform"]:
                arm_deltas = nearest_rotations(arm_deltas)  # a non-uniformly scaled object
        mats = np.broadcast_to(np.eye(4), (f, len(skel), 4, 4)).copy()
        moved = mats[:, bones]
        moved[..., :3, :3] = arm_deltas @ old_rot
        heads = state.points[rows][:, fixed["heads"]]
        moved[..., :3, 3] = heads @ obj_inv[:3, :3].T + obj_inv[:3, 3]
        mats[:, bones] = moved
        src = np.arange(f) if len(channels) == f else np.zeros(f, int)
        new = channels_from_pose_matrices(skel, mats, channels.frames[src], bones=bones)
        out = PoseChannels(channels.frames[src].copy(), channels.location[src].copy(),
                           channels.rotation[src].copy(), channels.scale[src].copy())
        out.location[:, bones] = new.location[:, bones]
        out.rotation[:, bones] = new.rotation[:, bones]
        out.scale[:, bones] = new.scale[:, bones]
        return out
