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

Everything is batched over a leading axis ``K`` of candidate poses (or of frames: the synthesis's rig of
a window, Section V-A).  Where no joint has turned before them, all the chains are solved in one batch
(:class:`_FreshChains`; :meth:`PointRig.chain_evaluator` for the synthesis's balance, which moves only
the pelvis).  :meth:`PointRig.to_channels` turns candidates back into local channels for writing keys, by
closed-form inverse FK of the moved bones (component-major 3x3 arithmetic; the bones that moved rigidly
with their parents can keep the channels they had, :meth:`PointRig.rigid_bones`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .fk import channels_from_orientations, channels_from_pose_matrices, offset_matrices
from .ik import DEFAULT_POLE, ChainLengths, two_bone_ik, two_bone_ik_prepared
from .roles import RoleMap
from .rotations import normalise_quaternions, rotvec_matrices, shortest_arc
from .skeleton import PoseChannels, Skeleton
from .vec import affine_inverse, cm_mul, cross3, inverse3, nearest_rotations, unit

SIDES: tuple[str, ...] = ("l", "r")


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


@dataclass
class Moves:
    """How :meth:`PointRig.evaluate` moves a batch of ``K`` candidates (Sections III-C and IV).

    Attributes:
        pelvis_offset: (K, 3) world translation of the whole body except the fixed feet.
        rotations: ordered steps (role, (K, 3) world rotation vector), applied one after the other about
            the role's joint (the rules' order: all of Lean Away, then Turn Away, then Recoil), each split
            over the role's bones in proportion to their length.
        elbow_flex: side -> (K,) extra elbow flexion (radians) about the elbow's hinge axis (startle).
        wrist_targets: side -> (K, 3) world wrist targets for arms re-solved by IK, or a callable
            ``f(points) -> (targets, swivels)`` called on the points after the rotations (Block places
            the hands relative to the pose the other rules produced).
        swivels: side -> (K,) elbow swivel (radians, 0 = the plane of ``arm_poles``, default elbow down;
            positive turns the elbow outward, away from the body, on both sides).
        arm_poles: side -> (K, 3) the direction each elbow points to at swivel 0 (default: down).
        outward: swivels are "outward positive" on both sides (Block); False takes them as
            :func:`.ik.two_bone_ik` does, right-handed about the shoulder-to-wrist axis (synthesis).
        fix_feet: keep the ankles and everything below them where they are and re-solve the legs.
        ankle_targets: side -> (K, 3) new ankle positions (planting a foot, Section III-B); the foot moves
            rigidly with its ankle.
        keep_reach: lower the body (the feet too; the leg chains put them back) where a leg could not
            reach its ankle, so the feet stay exactly where they are (Section IV's fixed feet).
        leg_poles: side -> (K, 3) the direction each knee points to off its hip-ankle line (default: where
            it points now).
    """

    pelvis_offset: np.ndarray | None = None
    rotations: list[tuple[str, np.ndarray]] | None = None
    elbow_flex: dict[str, np.ndarray] | None = None
    wrist_targets: dict[str, np.ndarray] | Callable | None = None
    swivels: dict[str, np.ndarray] | None = None
    arm_poles: dict[str, np.ndarray] | None = None
    outward: bool = True
    fix_feet: bool = True
    ankle_targets: dict[str, np.ndarray] | None = None
    keep_reach: bool = False
    leg_poles: dict[str, np.ndarray] | None = None


class PointRig:
    """A rig's points on one frame and the ways the rules and balance may move them.

    Args:
        skel: the skeleton.
        role_map: role -> bones (own bone first, then extra bones sharing its rotation).
        world: (B, 4, 4) world matrices of every bone on this frame (or (F, B, 4, 4): a rig of F frames,
            whose candidates are the frames).
        attached: name -> (owner bone index, (3,) world position) of extra points carried rigidly by a
            bone: head top, hand ends, toe tips, foot contact points, ...
        points: a function of the rig (its structure set: :attr:`names`, :attr:`index`) giving its
            (F, N, 3) points on every frame, for a caller that computes them itself (the synthesis has
            every attached point on every frame); by default the bones' heads and the attached positions.
    """

    def __init__(self, skel: Skeleton, role_map: RoleMap, world: np.ndarray,
                 attached: dict[str, tuple[int, np.ndarray]],
                 points: Callable[[PointRig], np.ndarray] | None = None) -> None:
        self.skel = skel
        self.role_map = role_map
        world = np.asarray(world, float)
        #: (F, B, 4, 4) the frames this rig stands for (F = 1 for a single pose); ``world`` is the first.
        self.worlds = world[None] if world.ndim == 3 else world
        self.world = self.worlds[0]
        # The rig's structure depends only on the skeleton, the role map and which bones carry the
        # attached points: built once per skeleton and shared by every frame's rig.
        cache = skel.derived.point_rigs
        key = (tuple((r, tuple(b)) for r, b in role_map.items()),
               tuple((n, int(o)) for n, (o, _) in attached.items()))
        struct = cache.get(key)
        if struct is None:
            struct = cache[key] = self._structure(skel, role_map, attached)
        self.__dict__.update(struct)
        #: (F, N, 3) the points on every frame; :attr:`positions` (N, 3) on the first.
        self.frame_positions = self._points(attached) if points is None else points(self)
        self.positions = self.frame_positions[0]
        self.arm_lengths = {s: self._lengths(self.arm[s]) for s in SIDES}
        self.leg_lengths = {s: self._lengths(self.leg[s]) for s in SIDES}
        #: The :class:`.rulerig.RuleRig` structures of this rig (its rigid groups, which do not depend on
        #: the threat), by torso bones and point weights.
        self.rule_structures: dict[tuple, dict] = {}

    def _points(self, attached: dict[str, tuple[int, np.ndarray]]) -> np.ndarray:
        """(F, N, 3) the bones' heads and the attached points on every frame, in the rig's order."""
        nf = len(self.worlds)
        heads = self.worlds[:, :, :3, 3][:, self.bones]
        if attached:
            pos = [np.asarray(p, float) for _, p in attached.values()]
            if all(p.shape == (3,) for p in pos):        # one position each: the same on every frame
                extra = np.broadcast_to(np.stack(pos), (nf, len(pos), 3))
            else:
                extra = np.stack([np.broadcast_to(p, (nf, 3)) for p in pos], axis=1)
            heads = np.concatenate([heads, extra], axis=1)
        return heads[:, self._entry_order]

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
        # Filled by _tracked, _chain_plan and _channels_constants, shared by the rigs of this structure.
        self._tracked_cache: dict = {}
        self._chain_plans: dict = {}
        self._constants: dict = {}
        return {k: self.__dict__[k] for k in ("bones", "slot", "_entry_order", "names", "index", "owner",
                                              "_desc", "moved", "sub", "joints", "arm", "leg", "_head_index",
                                              "foot_mask", "_tracked_cache", "_chain_plans", "_constants")}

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
    def evaluate(self, k: int, moves: Moves, track: np.ndarray | None = None) -> PoseState:
        """Move the points of ``k`` candidates by ``moves`` (Sections III-C and IV), in the paper's order:
        the pelvis and the joint rotations of the rules, the startle's elbow flexion, then the arm and leg
        chains (two-bone IK, the feet fixed).

        ``track``: slots (of :attr:`bones`) whose world rotation deltas to keep, in that order, in the
        returned state (default: every bone's; the balance search only needs the torso's).
        """
        mv = moves
        base = self.frame_positions
        if len(base) not in (1, k):
            raise ValueError(f"a rig of {len(base)} frames evaluates {len(base)} candidates, not {k}")
        base = np.broadcast_to(base, (k,) + base.shape[1:])
        pts = base.copy()
        subs = self.sub if track is None else self._tracked(tuple(int(t) for t in track))
        n_tracked = len(self.bones) if track is None else len(track)
        reached: dict[str, np.ndarray] = {}
        if mv.pelvis_offset is not None:
            pts += np.asarray(mv.pelvis_offset, float).reshape(k, 1, 3)
        deltas = self._turn_joints(pts, k, n_tracked, mv, subs)
        if mv.fix_feet and mv.keep_reach:
            self._keep_legs_in_reach(pts, base, mv.ankle_targets)
        wrist_targets, swivels = mv.wrist_targets, mv.swivels
        if callable(wrist_targets):
            wrist_targets, swivels = wrist_targets(pts)
        chains = self._chains(k, base, wrist_targets, swivels, mv.arm_poles,
                              mv.fix_feet or bool(mv.ankle_targets), mv.ankle_targets, mv.leg_poles)
        fresh = self._fresh_chains(chains, k, mv.outward) if chains and deltas is None else None
        if fresh is not None:
            deltas = fresh.solve(pts, base, reached, track)
        else:
            if deltas is None:
                deltas = np.broadcast_to(np.eye(3), (k, n_tracked, 3, 3)).copy()
            if chains:
                self._solve_chains(pts, deltas, reached, chains, base, mv.outward, subs)
        return PoseState(points=pts, deltas=deltas, reached=reached)

    def _turn_joints(self, pts: np.ndarray, k: int, n_tracked: int, mv: Moves, subs: dict
                     ) -> np.ndarray | None:
        """Apply the joint rotations and the elbow flexion of ``mv`` to ``pts`` (K, N, 3) in place; the
        (K, n_tracked, 3, 3) deltas they make, or None where no joint turns (every delta the identity:
        the chains then solve at once)."""
        # Every joint rotation of every step, converted in one batch, then applied in order.
        steps = [(bone, np.broadcast_to(np.asarray(rotvec, float), (k, 3)) * frac)
                 for role, rotvec in mv.rotations or () if role in self.joints
                 for bone, frac in self.joints[role]]
        if not steps and not mv.elbow_flex:
            return None
        deltas = np.broadcast_to(np.eye(3), (k, n_tracked, 3, 3)).copy()
        if steps:
            mats = rotvec_matrices(np.concatenate([rv for _, rv in steps])).reshape(len(steps), k, 3, 3)
            for (bone, _), rot in zip(steps, mats, strict=True):
                c = pts[:, self.head_point(bone)].copy()
                self._turn(pts, deltas, bone, rot, c, c, subs)
        for side, ang in (mv.elbow_flex or {}).items():
            sh, el, wr = self.arm[side]
            s, e, w = (pts[:, self.head_point(i)] for i in (sh, el, wr))
            axis = unit(unit(cross3(e - s, w - e), 1e-9, fallback=cross3(e - s, [0.0, 0.0, 1.0])), 1e-300)
            c = e.copy()
            flex = rotvec_matrices(axis * np.asarray(ang, float).reshape(k, 1))
            self._turn(pts, deltas, el, flex, c, c, subs)
        return deltas

    def chain_evaluator(self, k: int, wrist_targets: dict[str, np.ndarray] | None = None,
                        swivels: dict[str, np.ndarray] | None = None,
                        arm_poles: dict[str, np.ndarray] | None = None,
                        ankle_targets: dict[str, np.ndarray] | None = None,
                        leg_poles: dict[str, np.ndarray] | None = None,
                        outward: bool = True,
                        wrist_ride: dict[str, np.ndarray] | None = None) -> Callable[..., PoseState]:
        """``f(pelvis_offset, track=None)``, the :meth:`evaluate` of ``k`` candidates with these chains
        (``fix_feet=True``, no joint rotations) for one pelvis offset after another, as the synthesis's
        balance moves the body (Section V-A-2): the chains' targets, poles, swivels and lengths are
        gathered once for all of them.  ``wrist_ride``: side -> (k,) how much of the pelvis offset a
        wrist's target moves with (1: a hand carried by the body, 0: a target fixed in the world)."""
        base = np.broadcast_to(self.frame_positions, (k,) + self.frame_positions.shape[1:])
        chains = self._chains(k, base, wrist_targets, swivels, arm_poles, True, ankle_targets, leg_poles)
        fresh = self._fresh_chains(chains, k, outward) if len(self.frame_positions) in (1, k) else None
        # Each chain row's share of the pelvis offset its target moves with (legs: none).
        ride = None if not wrist_ride else np.concatenate([
            np.broadcast_to(np.asarray(wrist_ride.get(c[0][4:], 0.0), float), (k,))
            if c[0].startswith("arm_") else np.zeros(k) for c in chains])

        def evaluate(pelvis_offset: np.ndarray | None = None, track: np.ndarray | None = None) -> PoseState:
            off = None
            if ride is not None and pelvis_offset is not None:
                off = np.asarray(pelvis_offset, float).reshape(k, 3)
            if fresh is None:
                wrists = wrist_targets if off is None else {
                    s: np.broadcast_to(t, (k, 3)) + np.asarray(wrist_ride.get(s, 0.0), float)[..., None] * off
                    for s, t in (wrist_targets or {}).items()}
                return self.evaluate(k, Moves(pelvis_offset=pelvis_offset, wrist_targets=wrists,
                                              swivels=swivels, arm_poles=arm_poles, fix_feet=True,
                                              ankle_targets=ankle_targets, outward=outward,
                                              leg_poles=leg_poles), track=track)
            pts = base.copy()
            if pelvis_offset is not None:
                pts += np.asarray(pelvis_offset, float).reshape(k, 1, 3)
            reached: dict[str, np.ndarray] = {}
            rows = None if off is None else fresh.targets + ride[:, None] * np.tile(off, (len(chains), 1))
            deltas = fresh.solve(pts, base, reached, track, targets=rows)
            return PoseState(points=pts, deltas=deltas, reached=reached)

        return evaluate

    def _chains(self, k: int, base: np.ndarray, wrist_targets: dict | None, swivels: dict | None,
                arm_poles: dict | None, legs: bool, ankle_targets: dict | None,
                leg_poles: dict | None) -> list:
        """The IK chains to solve: (key, bones, (K, 3) target, pole or None, swivel or None) each, the arms
        of ``wrist_targets`` and, with ``legs``, both legs (to their ``ankle_targets`` or where the ankles
        are)."""
        chains = []
        for side, target in (wrist_targets or {}).items():
            chains.append(("arm_" + side, self.arm[side], np.broadcast_to(target, (k, 3)),
                           None if arm_poles is None else arm_poles.get(side),
                           None if swivels is None else swivels.get(side)))
        if legs:
            for side in SIDES:
                target = base[:, self.head_point(self.leg[side][2])]
                if ankle_targets and side in ankle_targets:
                    target = ankle_targets[side]
                pole = None if leg_poles is None else leg_poles.get(side)
                chains.append(("leg_" + side, self.leg[side], np.broadcast_to(target, (k, 3)), pole, None))
        return chains

    def _fresh_chains(self, chains: list, k: int, outward: bool) -> _FreshChains | None:
        """A :class:`_FreshChains` solving ``chains`` at once, or None where :meth:`_chain_plan` has none."""
        plan = self._chain_plan(tuple((c[0], c[1]) for c in chains))
        return None if plan is None else _FreshChains(self, chains, k, outward, plan)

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
        cache = self._tracked_cache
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

    def _chain_inputs(self, pts: np.ndarray, chains: list, outward: bool) -> tuple[np.ndarray, ...]:
        """The chains' roots, old mid and end joints, targets, poles, swivels and bone lengths, (C K, ...)
        rows chain after chain (see :meth:`_solve_chains`)."""
        k = pts.shape[0]
        roots, mids, ends, targets, poles, sw, l1, l2 = [], [], [], [], [], [], [], []
        for key, (b0, b1, b2), target, pole, swivel in chains:
            r, m, e = (pts[:, self.head_point(b)] for b in (b0, b1, b2))
            lengths = self.arm_lengths[key[-1]] if key.startswith("arm") else self.leg_lengths[key[-1]]
            if key.startswith("arm"):
                p = np.broadcast_to(DEFAULT_POLE if pole is None else pole, (k, 3))
                # "Outward" must mean away from the body on both sides: flip the sign where needed.
                sign = 1.0
                if outward:
                    centre = pts[:, self.role_point("back")] if "back" in self.role_map else pts[:, 0]
                    out_dir = cross3(target - r, p)
                    sign = np.where(np.sum(out_dir * (r - centre), axis=1) >= 0, 1.0, -1.0)
                sw.append(sign * (0.0 if swivel is None else np.broadcast_to(swivel, (k,))))
            else:
                if pole is None:
                    axis = target - r
                    axis = unit(axis, 1e-300)
                    p = (m - r) - np.sum((m - r) * axis, axis=1, keepdims=True) * axis
                else:
                    p = np.broadcast_to(pole, (k, 3))
                sw.append(np.zeros(k))
            roots.append(r)
            mids.append(m)
            ends.append(e)
            targets.append(target)
            poles.append(p)
            l1.append(np.full(k, lengths[0]))
            l2.append(np.full(k, lengths[1]))
        cat = np.concatenate
        return (cat(roots), cat(mids), cat(ends), cat(targets), cat(poles), cat(sw), cat(l1), cat(l2))

    @staticmethod
    def _chain_arcs(r: np.ndarray, m_old: np.ndarray, e_old: np.ndarray, targets: np.ndarray,
                    poles: np.ndarray, sw: np.ndarray, l1: np.ndarray, l2: np.ndarray
                    ) -> tuple[np.ndarray, ...]:
        """Two-bone IK of the chains (rows), and the shortest arcs turning the upper bone (about the root)
        and then the lower bone (about the new mid joint) onto the solution: (mid, end, reached, a1, a2)."""
        mid, end, ok = two_bone_ik(r, l1, l2, targets, pole=poles, swivel=sw)
        a1 = shortest_arc(m_old - r, mid - r)
        e1 = r + np.einsum("kij,kj->ki", a1, e_old - r)
        a2 = shortest_arc(e1 - mid, end - mid)
        return mid, end, ok, a1, a2

    def _solve_chains(self, pts: np.ndarray, deltas: np.ndarray, reached: dict[str, np.ndarray],
                      chains: list, base: np.ndarray, outward: bool = True, subs: dict | None = None) -> None:
        """Re-solve arm and leg chains by two-bone IK in one batch (Sections III-C-4, IV, V-A).

        Arms: elbow swivel from ``pole`` (default elbow down), positive outward on both sides; the hand
        follows the forearm.  Legs: the knee stays in its current plane and the foot keeps its
        orientation at its (new) ankle position.
        """
        k = pts.shape[0]
        r, m_old, e_old, targets, poles, sw, l1, l2 = self._chain_inputs(pts, chains, outward)
        mid, end, ok, a1, a2 = self._chain_arcs(r, m_old, e_old, targets, poles, sw, l1, l2)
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

    def _chain_plan(self, chains: tuple[tuple[str, tuple[int, int, int]], ...]) -> dict | None:
        """How :class:`_FreshChains` moves the points and bones of ``chains`` ((key, bones) each), cached
        per rig structure; None where the chains' subtrees overlap or a mid bone does not descend from its
        root bone (then :meth:`_solve_chains` turns them one after the other).

        ``turned`` (M,) the points the chains turn (not a leg's foot, which is placed afterwards) and
        ``chain`` (M,) whose; ``lower`` (M,) bool, those the lower bone carries (turned again about the
        mid joint); ``feet``/``foot_chain`` a leg's foot points; ``classes`` (P,) each bone slot's
        delta: 0 the identity, 1 + c chain c's upper arc, 1 + C + c its lower arc after the upper."""
        plans = self._chain_plans
        if chains in plans:
            return plans[chains]
        n_chains = len(chains)
        classes = np.zeros(len(self.bones), int)
        claimed = np.zeros(len(self.bones), bool)
        turned, chain, lower, feet, foot_chain = [], [], [], [], []
        plan: dict | None = None
        for c, (key, (b0, b1, b2)) in enumerate(chains):
            s0, s1, s2 = self.sub[b0], self.sub[b1], self.sub[b2]
            m0, m1 = self.moved[b0], self.moved[b1]
            if (claimed[s0].any() or not (s0.start <= s1.start and s1.stop <= s0.stop)
                    or not (s1.start <= s2.start and s2.stop <= s1.stop)):
                break
            claimed[s0] = True
            classes[s0] = 1 + c
            classes[s1] = 1 + n_chains + c
            foot: set[int] = set()
            if key.startswith("leg"):
                classes[s2] = 0
                foot = {int(x) for x in self.foot_mask[key[-1]]}
                feet += sorted(foot)
                foot_chain += [c] * len(foot)
            for q in range(m0.start, m0.stop):
                if q not in foot:
                    turned.append(q)
                    chain.append(c)
                    lower.append(m1.start <= q < m1.stop)
        else:
            lower_arr = np.array(lower, bool)
            plan = {"turned": np.array(turned, int), "chain": np.array(chain, int),
                    "lower": np.flatnonzero(lower_arr), "lower_chain": np.array(chain, int)[lower_arr],
                    "feet": np.array(feet, int), "foot_chain": np.array(foot_chain, int),
                    "ankles": np.array([self.head_point(b[2]) for _, b in chains], int),
                    "classes": classes}
        plans[chains] = plan
        return plan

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

    def to_channels(self, state: PoseState, channels: PoseChannels, i: int | None = 0,
                    keep: np.ndarray | None = None) -> PoseChannels:
        """Local channels of candidate ``i`` (or of every candidate, ``i=None``), ready to key.

        Inverse FK of the moved bones: bones in the point set get their new world orientation (their
        delta times their old one) and their new head, and :func:`.fk.channels_from_pose_matrices` turns
        that into channels; every other bone (fingers, twist and face bones) keeps its channels from
        ``channels`` (the frame's own: one frame, or one per candidate for a multi-frame rig) and so
        follows its parent.  With a non-uniformly scaled armature object the world deltas are taken to
        armature space and orthonormalised (the nearest rotation).  Where every bone of the point set
        inherits fully from its parent (Blender's usual case) the inverse FK works on the 3x3 parts of
        the bones of the point set only (:func:`.fk.channels_from_orientations`), without the 4x4
        matrices of every bone.

        ``keep``: bones of the point set that moved rigidly with their parents (:meth:`rigid_bones`)
        and whose channels in ``channels`` are the rig's own pose there (the caller vouches for that):
        their local channels are unchanged, so they are taken from ``channels`` in the form inverse FK
        gives them (the quaternion unit with w >= 0, no location on a connected bone) instead of being
        recomputed; one with a scale that is not positive (which inverse FK would split another way),
        or on a rig that does not inherit fully, is recomputed all the same.
        """
        skel = self.skel
        fixed = self._channels_constants()
        obj3, bones = fixed["obj3"], fixed["bones"]
        rows = np.arange(len(state.points)) if i is None else np.array([i])
        f = len(rows)
        src = np.arange(f) if len(channels) == f else np.zeros(f, int)
        out = PoseChannels(*(getattr(channels, a).copy() if len(channels) == f else getattr(channels, a)[src]
                             for a in ("frames", "location", "rotation", "scale")))
        # The bones recomputed (slots), and the slots whose new orientations and heads they need.
        conv = np.arange(len(bones))
        if keep is not None and len(keep) and fixed["simple"]:
            kept = np.isin(bones, np.asarray(keep, int))
            kept[kept] = np.all(out.scale[:, bones[kept]] > 0.0, axis=(0, 2))
            conv = np.flatnonzero(~kept)
            kb = bones[kept]
            q = normalise_quaternions(out.rotation[:, kb])
            q[q[..., 0] < 0.0] *= -1.0
            out.rotation[:, kb] = q
            out.location[:, kb[fixed["bone_connected"][kept]]] = 0.0
        if not len(conv):
            return out
        need = np.union1d(conv, fixed["parent_slots"][conv][~fixed["is_root"][conv]])
        # The bones' new orientations and heads in armature space, component-major (3, 3, F, N): their
        # deltas times their old orientations (the rig's frame of each candidate).
        worlds = self.worlds if len(self.worlds) == len(state.points) else self.worlds[[0]]
        old_rot = np.take(worlds, bones[need], axis=1)[..., :3, :3]
        deltas = np.take(state.deltas if i is None else state.deltas[rows], need, axis=1)
        if not fixed["identity"]:
            old_rot = fixed["obj_inv"][:3, :3] @ old_rot
            deltas = inverse3(obj3) @ deltas @ obj3
            if not fixed["uniform"]:
                deltas = nearest_rotations(deltas.reshape(-1, 3, 3)).reshape(deltas.shape)  # non-uniform
        old_rot = np.broadcast_to(old_rot, (len(state.points), len(need), 3, 3))
        if i is not None:
            old_rot = old_rot[rows]
        shape = (3, 3) + deltas.shape[:2]
        rot = cm_mul(*(np.ascontiguousarray(m.transpose(2, 3, 0, 1)).reshape(3, 3, -1)
                        for m in (deltas, old_rot))).reshape(shape)
        heads = np.take(state.points if i is None else state.points[rows], fixed["heads"][need], axis=1)
        if not fixed["identity"]:
            heads = heads @ fixed["obj_inv"][:3, :3].T + fixed["obj_inv"][:3, 3]
        heads = np.ascontiguousarray(heads.transpose(2, 0, 1))
        cb = bones[conv]
        if fixed["simple"]:
            at = np.searchsorted(need, conv)
            par = np.searchsorted(need, fixed["parent_slots"][conv])
            loc, quat, scale = channels_from_orientations(
                rot, heads, at, np.where(fixed["is_root"][conv], -1, par), fixed["offset_rot"][..., conv],
                fixed["offset_loc"][..., conv], np.flatnonzero(fixed["bone_connected"][conv]))
        else:
            mats = np.broadcast_to(np.eye(4), (f, len(skel), 4, 4)).copy()
            moved = mats[:, bones[need]]
            moved[..., :3, :3] = rot.transpose(2, 3, 0, 1)
            moved[..., :3, 3] = heads.transpose(1, 2, 0)
            mats[:, bones[need]] = moved
            new = channels_from_pose_matrices(skel, mats, channels.frames[src], bones=cb)
            loc, quat, scale = new.location[:, cb], new.rotation[:, cb], new.scale[:, cb]
        out.location[:, cb] = loc
        out.rotation[:, cb] = quat
        out.scale[:, cb] = scale
        return out

    def rigid_bones(self, state: PoseState) -> np.ndarray:
        """Bones of the point set (not roots) that moved rigidly with their parents in ``state``, whose
        local channels therefore did not change (see :meth:`to_channels`): the same delta as the parent
        on every candidate (exactly), and the head where that motion takes it from the parent's head (to
        1e-12 of the rig's size; a chain's lower bone turns about the solved mid joint, which its head
        meets only as closely as the chain's bone lengths match).  None on a rig whose bones do not all
        inherit fully from their parents."""
        fixed = self._channels_constants()
        if not fixed["simple"] or state.deltas.shape[1] != len(self.bones):
            return np.zeros(0, int)
        child = np.flatnonzero(~fixed["is_root"])
        par = fixed["parent_slots"][child]
        d = state.deltas
        same = np.all(d[:, child] == d[:, par], axis=(0, 2, 3))
        child, par = child[same], par[same]
        heads = fixed["heads"]
        base = self.frame_positions
        old = base[:, heads[child]] - base[:, heads[par]]
        new = state.points[:, heads[child]] - state.points[:, heads[par]]
        off = new - np.einsum("kcij,kcj->kci", d[:, par], np.broadcast_to(old, new.shape))
        tol = 1e-12 * max(float(np.abs(base).max()), 1.0)
        return fixed["bones"][child[np.all(np.abs(off) <= tol, axis=(0, 2))]]

    def _channels_constants(self) -> dict:
        """What :meth:`to_channels` needs that depends only on the rig's structure (computed once, shared
        by the rigs of the skeleton): the armature object's inverse, the bones of the point set, their
        head points and, for the closed form, their parents (slots), rest offsets and connected flags."""
        hit = self._constants.get("channels")
        if hit is not None:
            return hit
        skel = self.skel
        obj = skel.object_matrix
        obj_inv = affine_inverse(obj)
        gram = obj[:3, :3].T @ obj[:3, :3]
        bones = np.array(self.bones, int)
        parents = np.asarray(skel.parents)[bones]
        # Blender's usual case (``parent_pose @ offset @ basis``): local location, and a root or full
        # inheritance of the parent's rotation and scale.
        simple = np.asarray(skel.local_location, bool)[bones] & (
            (parents < 0) | (np.asarray(skel.inherit_rotation, bool)[bones]
                             & np.array([skel.inherit_scale[b] == "FULL" for b in bones])))
        offs = offset_matrices(skel)[bones]
        hit = self._constants["channels"] = {
            "obj3": obj[:3, :3], "obj_inv": obj_inv, "identity": bool(np.array_equal(obj, np.eye(4))),
            "uniform": bool(np.allclose(gram, np.eye(3) * gram[0, 0], rtol=1e-9, atol=1e-12)),
            "bones": bones, "heads": np.array([self.head_point(b) for b in self.bones], int),
            "simple": bool(simple.all()) and all(p < 0 or p in self.slot for p in parents.tolist()),
            "parent_slots": np.array([self.slot.get(int(p), 0) for p in parents], int),
            "is_root": parents < 0,
            "offset_rot": np.ascontiguousarray(offs[:, :3, :3].transpose(1, 2, 0))[:, :, None],
            "offset_loc": np.ascontiguousarray(offs[:, :3, 3].T)[:, None],
            "bone_connected": np.asarray(skel.connected, bool)[bones]}
        return hit


class _FreshChains:
    """:meth:`PointRig._solve_chains` where no joint has turned yet (every delta the identity), all chains
    at once by their :meth:`PointRig._chain_plan`: the same arcs, the points turned as
    :meth:`PointRig._turn` turns them (the lower bone's again about the new mid joint), the legs' feet
    placed at their ankles.  What does not depend on the points (targets, given poles and swivels,
    lengths) is gathered once, rows chain after chain as :meth:`PointRig._chain_inputs` has them."""

    def __init__(self, rig: PointRig, chains: list, k: int, outward: bool, plan: dict) -> None:
        self.rig, self.chains, self.k, self.plan = rig, chains, k, plan
        self.ids = np.array([[rig.head_point(b) for b in bones] for _, bones, *_ in chains], int)
        self.targets = np.concatenate([t for _, _, t, _, _ in chains])
        arm = [key.startswith("arm") for key, *_ in chains]
        # Dynamic inputs: a leg's pole where none is given (the knee's current plane), an arm's swivel
        # sign where "outward" depends on the pose; see PointRig._chain_inputs.
        self.dynamic = [j for j, (key, _b, _t, pole, _s) in enumerate(chains)
                        if (arm[j] and outward) or (not arm[j] and pole is None)]
        poles, sw, l1, l2 = [], [], [], []
        for j, (key, _bones, _t, pole, swivel) in enumerate(chains):
            lengths = rig.arm_lengths[key[-1]] if arm[j] else rig.leg_lengths[key[-1]]
            if arm[j]:
                poles.append(np.broadcast_to(DEFAULT_POLE if pole is None else pole, (k, 3)))
                sw.append(np.zeros(k) if swivel is None else 1.0 * np.broadcast_to(swivel, (k,)))
            else:
                poles.append(np.zeros((k, 3)) if pole is None else np.broadcast_to(pole, (k, 3)))
                sw.append(np.zeros(k))
            l1.append(np.full(k, lengths[0]))
            l2.append(np.full(k, lengths[1]))
        self.poles, self.sw = np.concatenate(poles), np.concatenate(sw)
        self.lengths = ChainLengths.of(np.concatenate(l1), np.concatenate(l2))   # two_bone_ik's terms
        self.pole_floor = (None if self.dynamic else
                           1e-6 * np.maximum(np.sqrt(np.einsum("fi,fi->f", self.poles, self.poles)), 1e-12))
        self.no_swivel = not self.dynamic and not np.any(self.sw)

    def solve(self, pts: np.ndarray, base: np.ndarray, reached: dict[str, np.ndarray],
              track: np.ndarray | None, targets: np.ndarray | None = None) -> np.ndarray:
        """Solve the chains on ``pts`` (K, N, 3) in place (``base``: the points before anything moved;
        ``targets``: the chains' rows of targets, if not the ones gathered), fill ``reached``; returns
        the (K, P or len(track), 3, 3) deltas: the identity, a chain's upper arc, or its lower arc times
        its upper arc."""
        k, plan, n_chains = self.k, self.plan, len(self.chains)
        r, m_old, e_old = np.ascontiguousarray(pts[:, self.ids].transpose(2, 1, 0, 3)).reshape(3, -1, 3)
        poles, sw = self.poles, self.sw
        if self.dynamic:
            sub = [self.chains[j] for j in self.dynamic]
            _r, _m, _e, _t, p_dyn, s_dyn, _l1, _l2 = self.rig._chain_inputs(pts, sub, True)
            poles, sw = poles.copy(), sw.copy()
            for i, j in enumerate(self.dynamic):
                rows, dyn = slice(j * k, (j + 1) * k), slice(i * k, (i + 1) * k)
                poles[rows], sw[rows] = p_dyn[dyn], s_dyn[dyn]
        goal = self.targets if targets is None else targets
        mid, end, ok = two_bone_ik_prepared(r, goal, self.lengths, poles, None if self.no_swivel else sw,
                                            self.pole_floor)
        a1 = shortest_arc(m_old - r, mid - r)
        e1 = r + np.einsum("kij,kj->ki", a1, e_old - r)
        a2 = shortest_arc(e1 - mid, end - mid)
        for j, (key, *_rest) in enumerate(self.chains):
            reached[key] = ok[j * k:(j + 1) * k]
        # (K, C, ...) per frame and chain.
        a1 = a1.reshape(n_chains, k, 3, 3).transpose(1, 0, 2, 3)
        a2 = a2.reshape(n_chains, k, 3, 3).transpose(1, 0, 2, 3)
        r = r.reshape(n_chains, k, 3).transpose(1, 0, 2)
        mid = mid.reshape(n_chains, k, 3).transpose(1, 0, 2)
        turned, chain, lower, lc = plan["turned"], plan["chain"], plan["lower"], plan["lower_chain"]
        if len(turned):
            rc = r[:, chain]
            q = np.einsum("kmij,kmj->kmi", a1[:, chain], pts[:, turned] - rc) + rc
            if len(lower):
                mc = mid[:, lc]
                q[:, lower] = np.einsum("kmij,kmj->kmi", a2[:, lc], q[:, lower] - mc) + mc
            pts[:, turned] = q
        if len(plan["feet"]):
            # The feet keep their origination orientation and sit at their (reached) ankle positions.
            end = end.reshape(n_chains, k, 3).transpose(1, 0, 2)
            fc = plan["foot_chain"]
            a0 = base[:, plan["ankles"]]
            pts[:, plan["feet"]] = base[:, plan["feet"]] + (end[:, fc] - a0[:, fc])
        classes = plan["classes"] if track is None else plan["classes"][np.asarray(track, int)]
        if not len(classes):
            return np.zeros((k, 0, 3, 3))
        table = np.empty((k, 1 + 2 * n_chains, 3, 3))
        table[:, 0] = np.eye(3)
        table[:, 1:1 + n_chains] = a1
        table[:, 1 + n_chains:] = a2 @ a1
        return table[:, classes]
