"""The anticipation poses of one threat: origination, startle and the balanced sustained pose.

This module strings the paper's Sections together for one threat and one clip:

1. origination pose (Section III-B): the mocap pose at the impact frame, with both feet planted: if
   only one foot is planted there, the root and the free foot move as the mocap does over a short
   look-ahead (10 frames at 120 Hz) and the free foot is put down on the ground with leg IK (where the
   mocap plants it next if its foot is still high then, :func:`foot_sources`); a foot more than 5 mm
   off its floor is put on it;
2. the rules in the paper's order (Section III-C, Table I): Lean Away, Turn Away, Recoil, Block;
3. balance (Section IV): BFGS (L-BFGS-B) over the pelvis position and the seven control terms toward
   ``COM_des`` = a look-ahead frame's COM plus the brace offset toward the threat;
4. startle (Section III-D): 0.2 of the maximum recoiled pose and 0.8 of the mocap a short look-ahead
   after recognition (where the startle peaks, 130-180 ms), the head turned 40% toward the threat, no
   balance.

Everything is in world units (the rig's Blender units); ``metres_per_unit`` converts the physical
quantities (threat radius, brace offset, clearances).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from . import body, rules
from .balance import PELVIS_SCALE_M, BalanceResult, Targets, balance, rule_residuals
from .caches import remember
from .contact import (
    HEIGHT_TOL_M,
    clamp_into_polygon,
    foot_floors,
    foot_points,
    support_margin,
    support_polygon,
)
from .fk import channels_from_pose_matrices, world_matrices
from .frame import FRAME_CUES, character_frame
from .pose import SIDES, Moves, PointRig, PoseState
from .rig import RigModel
from .rulerig import RuleRig
from .rules import Controls
from .skeleton import PoseChannels
from .threads import single_blas_thread
from .threat import Threat
from .timing import SLACK_S, STARTLE_S, startle_key
from .vec import horizontal, unit

#: Look-ahead of the paper: 10 frames at 120 Hz.
LOOKAHEAD_S: float = 10.0 / 120.0
#: Foot points this close (m) to the floor count in the support polygon: the clip analysis's own height
#: (twice the planted-foot height tolerance), so the pose and the clip agree on what supports.
CONTACT_HEIGHT_M: float = 2.0 * HEIGHT_TOL_M
#: COM_des is kept at least this far (m) inside the support polygon.
POLYGON_MARGIN_M: float = 0.02
#: The pelvis's speed allowance over the capture's (issue 11): this fraction of it plus this (m/s); the
#: sustained pose's pelvis offset is sized so that the blend to it stays within ``PELVIS_BUDGET_SAFETY``
#: of it (the synthesis's time warp and its own balance shift take the rest).
PELVIS_EXTRA_FRACTION: float = 0.25
PELVIS_EXTRA_M_S: float = 0.5
PELVIS_BUDGET_SAFETY: float = 0.7
#: A threat whose from-direction is more than 100 degrees from the facing comes "from behind" (Section VI).
BEHIND_COS: float = float(np.cos(np.radians(100.0)))
TORSO_ROLES: tuple[str, ...] = ("pelvis", "waist", "back", "neck", "head")


def lookahead_frames(fps: float, seconds: float = LOOKAHEAD_S) -> int:
    """The look-ahead in frames at ``fps`` (10 at 120 fps, 2 at 24 fps; at least 1)."""
    return max(1, int(round(seconds * fps)))


# ----------------------------------------------------------------------------------------------------
# Points of one frame


#: How many frames' point rigs are kept (live preview re-solves one frame while the threat moves).
POINT_RIG_CACHE: int = 8


@dataclass
class FrameRig:
    """One frame's :class:`PointRig` and what every threat solved on that frame shares: the COM weights
    (Section IV), the character's facing (Section III-A) and the support polygon, each computed when
    first asked for."""

    model: RigModel
    rig: PointRig
    polygons: dict[tuple[float, float], np.ndarray] = field(default_factory=dict)

    @cached_property
    def com_weights(self) -> np.ndarray:
        """(N,) :func:`.body.com_weights` of the rig's points."""
        return body.com_weights(self.rig, self.model.total_mass, self.model.sex)

    @cached_property
    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """The character's facing and left (3,) on this frame (:func:`.frame.character_frame`)."""
        return character_axes(self.rig)

    def com(self, state: PoseState) -> np.ndarray:
        """(K, 3) whole-body COM of a batch of candidate poses (de Leva segments, Section IV)."""
        return np.einsum("n,knj->kj", self.com_weights, state.points)

    def polygon(self, ground: float, max_height: float) -> np.ndarray:
        """(N, 2) the frame's support polygon with both feet on the ground (read-only)."""
        poly = self.polygons.get((ground, max_height))
        if poly is None:
            rig = self.rig
            base = PoseState(rig.positions[None], np.broadcast_to(np.eye(3), (1, len(rig.bones), 3, 3)), {})
            poly = self.polygons[(ground, max_height)] = polygon_of(rig, base, 0, ground, max_height)
            poly.flags.writeable = False
        return poly


_FRAME_RIGS: dict[tuple[int, bytes], FrameRig] = {}


def frame_rig(model: RigModel, world: np.ndarray) -> FrameRig:
    """The :class:`FrameRig` of one frame's world matrices (B, 4, 4) of ``model``.

    Built once and kept (the last :data:`POINT_RIG_CACHE` frames), so re-solving the same frame for a
    moved threat does not rebuild it; its rig's arrays are read-only.  (An entry holds its model, so
    the model's ``id`` in the key is not reused while the entry lives.)
    """
    world = np.ascontiguousarray(world, float)
    key = (id(model), world.tobytes())
    fr = _FRAME_RIGS.get(key)
    if fr is None:
        rig = PointRig(model.skeleton, model.role_map, world, model.point_rig_attachments(world))
        for arr in (rig.frame_positions, rig.worlds):
            arr.flags.writeable = False
        fr = FrameRig(model, rig)
    return remember(_FRAME_RIGS, key, fr, POINT_RIG_CACHE)   # most recent last


def point_rig(model: RigModel, world: np.ndarray) -> PointRig:
    """A :class:`PointRig` of one frame's world matrices (B, 4, 4): joints, body points and foot points
    (:func:`frame_rig`'s)."""
    return frame_rig(model, world).rig


def foot_point_indices(rig: PointRig) -> dict[str, np.ndarray]:
    """Side -> indices of the foot contact points in ``rig``."""
    return {s: np.array([i for n, i in rig.index.items() if n.startswith(f"foot_{s}:")], int) for s in SIDES}


def polygon_of(rig: PointRig, state: PoseState, i: int, ground: float, max_height: float) -> np.ndarray:
    """(N, 2) support polygon of candidate ``i`` with both feet on the ground (Section IV)."""
    idx = foot_point_indices(rig)
    feet = {s: state.points[i:i + 1, idx[s]] for s in SIDES}
    planted = {s: np.array([True]) for s in SIDES}
    return support_polygon(feet, planted, 0, ground=ground, max_height=max_height)


# ----------------------------------------------------------------------------------------------------
# The threat as the rules see it


@dataclass
class ThreatSetup:
    """A threat expressed for the rules on one frame (world units; Section III-A)."""

    travel: np.ndarray          # (3,) unit direction of travel at impact
    collision: np.ndarray       # (3,) collision point
    radius: float               # world units
    speed: float                # m/s
    size: float                 # 0..1
    region: str                 # head, chest or pelvis
    from_behind: bool
    brace: float                # world units
    facing: np.ndarray          # (3,) character facing on the impact frame
    left: np.ndarray            # (3,)


def resolve_region(threat_region: str, rig: PointRig, collision: np.ndarray) -> str:
    """'auto' picks the body region (head, chest, pelvis) whose joint is nearest in height (Section VI)."""
    if threat_region in ("head", "chest", "pelvis"):
        return threat_region
    z = collision[2]
    cand = {"head": "head", "chest": "back", "pelvis": "pelvis"}
    heights = {k: rig.positions[rig.role_point(r)][2] for k, r in cand.items() if r in rig.role_map}
    return min(heights, key=lambda k: abs(heights[k] - z))


#: Body radii (m) around the segment lines for :func:`inside_body`: head, trunk, limbs.
BODY_RADII_M: dict[str, float] = {"head": 0.09, "trunk": 0.12, "limb": 0.05}


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-300), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def inside_body(model: RigModel, world: np.ndarray, point: np.ndarray) -> str | None:
    """Which body part ``point`` (world units) lies inside on the pose ``world`` (B, 4, 4), or None.

    The body is approximated by capsules around its segment lines (:data:`BODY_RADII_M`): the head from
    its joint to its top, the trunk from the neck to the mid-hip, and the arms and legs.  A threat whose
    centre at impact is inside the body is not a threat the rules can answer (Section III-A).
    """
    pts = {k: v[0] for k, v in model.points(np.asarray(world, float)[None]).items()}
    mpu = model.metres_per_unit
    p = np.asarray(point, float)
    mid_hip = 0.5 * (pts["hip_l"] + pts["hip_r"])
    top = pts.get("neck", pts["head"])
    parts = [("head", pts["head"], pts["head_top"], "head"), ("trunk", top, mid_hip, "trunk")]
    for s, side in (("l", "left"), ("r", "right")):
        parts += [(f"{side} arm", pts[f"shoulder_{s}"], pts[f"elbow_{s}"], "limb"),
                  (f"{side} forearm", pts[f"elbow_{s}"], pts[f"wrist_{s}"], "limb"),
                  (f"{side} thigh", pts[f"hip_{s}"], pts[f"knee_{s}"], "limb"),
                  (f"{side} shin", pts[f"knee_{s}"], pts[f"ankle_{s}"], "limb")]
    for name, a, b, kind in parts:
        if _segment_distance(p, a, b) * mpu < BODY_RADII_M[kind]:
            return name
    return None


def character_axes(rig: PointRig) -> tuple[np.ndarray, np.ndarray]:
    """The character's facing and left (3,) on the frame of ``rig`` (:func:`.frame.character_frame` of
    the cues it reads, as ``points_dict`` would give them: roles, then attached points)."""
    cues = {}
    for k in FRAME_CUES:
        if k in rig.role_map:
            cues[k] = rig.positions[rig.role_point(k)][None]
        if k in rig.index:
            cues[k] = rig.positions[rig.index[k]][None]
    facing, left = character_frame(cues)
    return facing[0], left[0]


def threat_setup(threat: Threat, model: RigModel, rig: PointRig,
                 axes: tuple[np.ndarray, np.ndarray] | None = None) -> ThreatSetup:
    """The rules' view of ``threat`` on the frame of ``rig`` (the origination pose); ``axes``: the
    character's facing and left there (:func:`character_axes`, where the caller has them)."""
    mpu = model.metres_per_unit
    facing, left = character_axes(rig) if axes is None else axes
    travel = np.asarray(threat.direction, float)
    from_dir = unit(horizontal(-travel))
    return ThreatSetup(
        travel=travel, collision=np.asarray(threat.collision_point, float),
        radius=float(threat.radius) / mpu, speed=float(threat.speed), size=float(threat.size),
        region=resolve_region(threat.target_region, rig, threat.collision_point),
        from_behind=bool(np.dot(from_dir, facing) < BEHIND_COS),
        brace=float(threat.brace_offset) / mpu, facing=facing, left=left,
    )


# ----------------------------------------------------------------------------------------------------
# The rig's roles as the rules use them


def _present(rig: PointRig, role: str) -> str | None:
    """The role that carries ``role``'s rotation on this rig (waist -> back, neck -> head when absent)."""
    fallbacks = {"waist": ("waist", "back"), "neck": ("neck", "head"), "pelvis": ("pelvis",),
                 "back": ("back",), "head": ("head",), "clavicle_l": ("clavicle_l", "shoulder_l"),
                 "clavicle_r": ("clavicle_r", "shoulder_r")}
    for r in fallbacks.get(role, (role,)):
        if r in rig.role_map:
            return r
    return None


# ----------------------------------------------------------------------------------------------------
# Results


@dataclass
class SustainedResult:
    """The sustained pose (Sections III-C and IV) and how the balance search got there."""

    pose: PoseChannels                  # the balanced sustained pose (Fig. 2, orange)
    controls_before: dict[str, float]
    controls_after: dict[str, float]
    pelvis_offset_m: np.ndarray
    com_before: np.ndarray
    com_after: np.ndarray
    com_des: np.ndarray
    margin_before_m: float
    margin_after_m: float
    polygon: np.ndarray
    balance: BalanceResult
    blocking: dict[str, bool]
    region: str
    from_behind: bool
    #: how far (m, each horizontal axis) the balance could move the pelvis (:func:`pelvis_budget_m`)
    pelvis_budget_m: float | None = None
    #: (rig, origination channels, rule-pose state, balanced state): what the properties below need.
    states: tuple = field(default=(), repr=False)

    @cached_property
    def points(self) -> dict[str, np.ndarray]:
        """The balanced pose's named points (3,), world units (computed when first read)."""
        rig, _, _, balanced = self.states
        return rig.points_dict(balanced, 0)

    @cached_property
    def rules_pose(self) -> PoseChannels:
        """The rules' pose before balance (Fig. 2, yellow), computed when first read."""
        rig, channels, rules_state, _ = self.states
        return _channels(rig, rules_state, channels)

    def report(self, metres_per_unit: float) -> dict:
        """A JSON-ready summary (metres, degrees-free control terms, iterations, errors)."""
        return {
            "controls_before": self.controls_before, "controls_after": self.controls_after,
            "pelvis_offset_m": self.pelvis_offset_m.tolist(),
            "pelvis_budget_m": self.pelvis_budget_m,
            "pelvis_budget_binding": bool(self.pelvis_budget_m is not None and np.abs(
                self.pelvis_offset_m[:2]).max() >= self.pelvis_budget_m - 1e-4),
            "com_before_m": (self.com_before * metres_per_unit).tolist(),
            "com_after_m": (self.com_after * metres_per_unit).tolist(),
            "com_des_m": (self.com_des * metres_per_unit).tolist(),
            "support_margin_before_m": self.margin_before_m, "support_margin_after_m": self.margin_after_m,
            "iterations": self.balance.iterations, "evaluations": self.balance.evaluations,
            "converged": self.balance.success, "errors_before": self.balance.errors_before,
            "errors_after": self.balance.errors_after, "blocking": self.blocking, "region": self.region,
            "from_behind": self.from_behind,
        }


@dataclass
class BalanceProblem:
    """Eq. (1) for one threat on one frame, as the balance search sees it (Section IV).

    ``evaluate(X)`` takes (K, 10) candidates (pelvis offset in 0.1 m, then the seven control terms) and
    returns the residuals of each term; its first call must have the rule pose ``x0`` as its first row
    (that is what the hands, torso and pelvis height are held to).
    """

    frame: FrameRig
    rig: PointRig
    setup: ThreatSetup
    fast: RuleRig
    x0: np.ndarray
    controls0: Controls
    com_des: np.ndarray
    polygon: np.ndarray
    evaluate: Callable[[np.ndarray], dict[str, np.ndarray]]
    first: dict


def balance_problem(model: RigModel, world: np.ndarray, threat: Threat, com_lookahead: np.ndarray,
                    ground: float, brace_limit_m: float | None = None) -> BalanceProblem:
    """The balance search's problem for ``threat`` on the origination pose ``world`` (Section IV);
    ``brace_limit_m``: the brace no longer than this (m)."""
    mpu = model.metres_per_unit
    fr = frame_rig(model, world)
    rig = fr.rig
    setup = threat_setup(threat, model, rig, fr.axes)
    c0 = rules.initial_controls(setup.speed, setup.size, from_behind=setup.from_behind)
    x0 = np.concatenate([np.zeros(3), c0.as_array()])
    torso_bones = [rig.skel.index(rig.role_map[r][0]) for r in TORSO_ROLES if r in rig.role_map]
    # The search evaluates the rule pose on rigid groups of bones (:class:`.rulerig.RuleRig`).
    fast = RuleRig(rig, setup, fr.com_weights, lambda role: _present(rig, role), torso_bones,
                   mpu)
    max_h = CONTACT_HEIGHT_M / mpu
    # The feet stay where they are: the origination pose's support polygon.
    poly = fr.polygon(ground, max_h)
    # COM_des: the look-ahead COM braced toward the threat, kept inside the support polygon.
    toward = unit(horizontal(-setup.travel))
    brace = setup.brace if brace_limit_m is None else min(setup.brace, brace_limit_m / mpu)
    des = np.asarray(com_lookahead, float) + brace * toward
    des[:2] = clamp_into_polygon(des[:2], poly, POLYGON_MARGIN_M / mpu)
    first: dict = {}

    def evaluate(xs: np.ndarray) -> dict[str, np.ndarray]:
        pose = fast.evaluate(xs)
        if not first:
            # The search's first batch starts with the rule pose itself (x0): what Eq. (1) holds on to.
            first["pose"] = pose
            first["targets"] = Targets(com_des=des, wrists={s: w[0] for s, w in pose.wrists.items()},
                                       torso=pose.torso[0], pelvis_z=float(pose.pelvis_z[0]))
        return rule_residuals(pose, first["targets"], mpu)

    return BalanceProblem(frame=fr, rig=rig, setup=setup, fast=fast, x0=x0, controls0=c0, com_des=des,
                          polygon=poly, evaluate=evaluate, first=first)


@single_blas_thread
def sustained_pose(model: RigModel, world: np.ndarray, channels: PoseChannels, threat: Threat,
                   com_lookahead: np.ndarray, ground: float,
                   pelvis_budget_m: float | None = None) -> SustainedResult:
    """The balanced sustained pose for ``threat`` from the origination pose (Sections III-C and IV).

    Args:
        model: the rig model.
        world: (B, 4, 4) world matrices of the origination pose (both feet planted).
        channels: its local channels (F = 1), for the bones the rules do not touch.
        threat: the threat (world units for the collision point, metres and seconds otherwise).
        com_lookahead: (3,) COM of the look-ahead mocap frame (Section IV).
        ground: floor height (world units).
        pelvis_budget_m: how far (m, each horizontal axis) the balance may move the pelvis from the
            origination pose (:func:`pelvis_budget_m`); None: no limit.  Where the hips so held would
            leave the COM outside the support polygon, and further out than the rule pose's, the
            brace, which the hips carry, is cut to the budget and the search run again.
    """
    mpu = model.metres_per_unit
    reach = None if pelvis_budget_m is None else pelvis_budget_m / PELVIS_SCALE_M

    def solve(brace_limit_m: float | None):
        problem = balance_problem(model, world, threat, com_lookahead, ground, brace_limit_m)
        result = balance(problem.evaluate, problem.x0, pelvis_reach=reach)
        state1 = problem.fast.state(result.x[None])
        com1 = problem.frame.com(state1)[0]
        com0 = problem.first["pose"].com[0]
        return problem, result, state1, com0, com1

    problem, result, state1, com0, com1 = solve(None)
    if pelvis_budget_m is not None and support_margin(com1[:2], problem.polygon) < min(
            0.0, support_margin(com0[:2], problem.polygon)):
        problem, result, state1, com0, com1 = solve(pelvis_budget_m)
    rig, setup, fast, x0, c0 = problem.rig, problem.setup, problem.fast, problem.x0, problem.controls0
    des, poly, first = problem.com_des, problem.polygon, problem.first
    active = first["pose"].active
    c1 = Controls.from_array(result.x[3:]).clipped()
    return SustainedResult(
        pose=rig.to_channels(state1, channels),
        controls_before=c0.as_dict(), controls_after=c1.as_dict(),
        pelvis_offset_m=result.x[:3] * PELVIS_SCALE_M,
        com_before=com0, com_after=com1, com_des=des,
        margin_before_m=support_margin(com0[:2], poly) * mpu,
        margin_after_m=support_margin(com1[:2], poly) * mpu,   # the feet have not moved (to 1e-12)
        polygon=poly, balance=result, blocking=active, region=setup.region, from_behind=setup.from_behind,
        pelvis_budget_m=pelvis_budget_m, states=(rig, channels, fast.state(x0[None]), state1),
    )


@single_blas_thread
def _channels(rig: PointRig, state: PoseState, channels: PoseChannels) -> PoseChannels:
    return rig.to_channels(state, channels)


@single_blas_thread
def startle_pose(model: RigModel, world: np.ndarray, channels: PoseChannels, threat: Threat) -> PoseChannels:
    """The startle pose (Section III-D) on the mocap frame where the startle peaks (``world``, ``channels``).

    0.2 of the way from the mocap toward the maximum recoiled pose (clavicles up, upper arms in,
    elbows flexed, Table I maxima) and the head turned 40% of the way toward the threat; no balance.
    """
    fr = frame_rig(model, world)
    rig = fr.rig
    setup = threat_setup(threat, model, rig, fr.axes)
    w = rules.STARTLE_RECOIL_WEIGHT
    rec = rules.max_recoil(setup.facing, setup.left)
    steps = []
    for joint in ("clavicle_l", "clavicle_r", "shoulder_l", "shoulder_r"):
        r = joint if joint in rig.role_map else None
        if r is not None:
            steps.append((r, w * rec[joint]))
    toward = unit(horizontal(-setup.travel))
    phi = np.arctan2(np.cross(setup.facing, toward)[2], np.dot(setup.facing, toward))
    neck = _present(rig, "neck")
    steps.append((neck, rules.startle_head_turn(phi)["neck"]))
    flex = {s: np.array([w * rec["elbow_flex"][0]]) for s in SIDES}
    state = rig.evaluate(1, Moves(rotations=steps, elbow_flex=flex, fix_feet=False))
    return rig.to_channels(state, channels)


class AnticipationError(ValueError):
    """A threat on a frame the anticipation cannot answer (Section III-B: a foot in a deliberate upward
    motion, both feet in the air, a foot that does not come down before the clip ends)."""


#: How long (s) after the impact frame a foot in the air may take to land: a walking or running swing
#: lands within it (0.35-0.45 s; a sneaking step up to 0.9 s); a foot longer in the air is in a kick, a
#: hop or a jump.
LANDING_MAX_S: float = 1.0
#: A foot whose lowest contact point is further than this (m) from its floor (above it; a free foot also
#: under it) is put on the floor at the key (Section III-B: both feet on the ground; half of issue 11's
#: 1 cm, so the core's and the ``check`` instrument's foot models, a few mm apart, both see it down).
FLOOR_TOL_M: float = 0.005
#: A free foot takes the flattest of the mocap's planted frames within this time (s) of its landing:
#: the sole as the mocap puts it down (heel strike to foot flat), not the heel strike's raised toe.
FOOT_FLAT_S: float = 0.12
#: The root's look-ahead motion is cut short where it would take a hip further than this fraction of
#: its leg's length from that leg's ankle (the reach the leg IK can meet without lifting the foot).
ROOT_REACH: float = 0.98


def _side_name(s: str) -> str:
    return "left" if s == "l" else "right"


def landing_frame(planted: np.ndarray, start: int, limit: int) -> int | None:
    """The first index ``>= start`` and ``<= limit`` where ``planted`` (F,) is set, or None."""
    hit = np.flatnonzero(np.asarray(planted[start:limit + 1], bool))
    return None if len(hit) == 0 else start + int(hit[0])


def foot_sources(planted: dict[str, np.ndarray], fi: int, ahead: int, fps: float, frames: np.ndarray,
                 strict: bool = True, notes: list[str] | None = None) -> dict[str, int]:
    """Side -> the clip frame index whose foot pose each foot takes in the origination (Section III-B).

    A foot planted at the impact index ``fi`` keeps its own pose there.  A free foot takes the pose of
    its look-ahead frame ``ahead`` if the mocap has it down by then, else of the frame where the mocap
    next puts it down: its look-ahead ground position, with the sole as the mocap plants it, and where
    the mocap's foot goes on standing after the impact, so the synthesis can hold it without a slide.
    When both feet are in the air, or a free foot does not land within :data:`LANDING_MAX_S` of the
    impact (a kick, a hop, a jump, or the end of the clip), the paper's technique cannot bring the foot
    down (Section III-B): with ``strict`` that raises :class:`AnticipationError` (in the animator's
    words); otherwise such a foot takes its look-ahead frame (:func:`plant_feet` puts it on the floor
    there) and the message goes to ``notes``.
    """
    at = f"frame {frames[fi]:g}"

    def refuse(msg: str) -> None:
        if strict:
            raise AnticipationError(msg)
        if notes is not None:
            notes.append(msg.split(": the anticipation")[0] + ": put it down at its look-ahead position")

    if not any(bool(planted[s][fi]) for s in SIDES):
        refuse(f"on {at} both feet are in the air (a jump or a kick): the anticipation needs a foot on "
               f"the ground at the impact; pick an impact frame where one foot stands")
    limit = min(len(frames) - 1, fi + int(np.ceil(LANDING_MAX_S * fps)))
    out = {}
    for s in SIDES:
        if planted[s][fi]:
            out[s] = fi
            continue
        j = landing_frame(planted[s], min(ahead, len(frames) - 1), limit)
        if j is None:
            end = " before the clip ends" if limit == len(frames) - 1 else f" within {LANDING_MAX_S:g} s"
            refuse(f"on {at} the {_side_name(s)} foot is in the air and does not come down{end} (a kick "
                   f"or a hop in progress): the anticipation needs both feet on the ground at the impact; "
                   f"pick an impact frame where that foot is down or about to land")
            j = min(ahead, len(frames) - 1)
        out[s] = j
    return out


def flattest_frame(model: RigModel, world: np.ndarray, planted: np.ndarray, j: int, side: str,
                   fps: float) -> int:
    """The frame from ``j`` on, within :data:`FOOT_FLAT_S` and while ``planted`` (F,) holds, where the
    mocap's ``side`` foot lies flattest (the least spread in height of its contact points): where the
    sole is down after the landing at ``j`` (Section III-B)."""
    n = max(1, int(round(FOOT_FLAT_S * fps)))
    stop = j + 1
    while stop < min(len(planted), j + n + 1) and planted[stop]:
        stop += 1
    heights = model.foot_points(world[j:stop])[side][..., 2]
    return j + int(np.argmin(np.ptp(heights, axis=1)))


def _subtree(skel, root: int) -> np.ndarray:
    """``root`` and every bone below it (indices)."""
    out, todo = [], [root]
    while todo:
        b = todo.pop()
        out.append(b)
        todo.extend(skel.children(b))
    return np.array(sorted(out), int)


def _root_offset(hips: dict[str, np.ndarray], targets: dict[str, np.ndarray], reach: dict[str, float],
                 offsets: np.ndarray) -> np.ndarray:
    """The first of the root's candidate ``offsets`` (K, 3) (the mocap's root motion from the look-ahead
    on) that keeps each hip within :data:`ROOT_REACH` of its leg's length from its ankle target, or where
    none does, the one that over-reaches least (the body is then lowered for the rest)."""
    worst = np.zeros(len(offsets))
    for s in SIDES:
        d = np.linalg.norm(hips[s][None] + offsets - targets[s][None], axis=1)
        worst = np.maximum(worst, d / max(reach[s], 1e-300))
    ok = worst <= ROOT_REACH
    return offsets[int(np.argmax(ok)) if ok.any() else int(np.argmin(worst))]


def plant_feet(model: RigModel, world: np.ndarray, world_ahead: np.ndarray, channels: PoseChannels,
               planted: dict[str, bool], ground: float, feet_from: dict[str, np.ndarray] | None = None,
               root_path: np.ndarray | None = None, floors: dict[str, float] | None = None,
               place_xy: dict[str, np.ndarray] | None = None
               ) -> tuple[np.ndarray | None, PoseChannels, list[str]]:
    """The origination pose with both feet on the ground (Section III-B).

    Each foot takes the pose ``feet_from[side]`` (that foot's world matrices (B, 4, 4) on the frame
    :func:`foot_sources` picks; default: ``world_ahead`` for a free foot, ``world`` for a planted one):
    the sole lies as the mocap plants it.  A foot whose lowest contact point is more than
    :data:`FLOOR_TOL_M` above its floor (``floors[side]``, where the mocap's foot rests,
    :func:`.contact.foot_floors`; without them a free foot's is ``ground`` and a planted foot stays) is
    lowered onto it, and a free foot more than that under it is raised onto it; a planted foot is never
    raised.  ``place_xy[side]`` (2,) moves that
    foot's ankle there horizontally (the foot keeps its source frame's orientation).
    If a foot was free, the root moves as the mocap moves over the look-ahead (to ``world_ahead``), or on
    along the mocap's root path ``root_path`` (K, 3) (its pelvis from the look-ahead frame to the free
    foot's frame) to the first place both legs reach their feet without lifting them
    (:data:`ROOT_REACH`; the body is lowered for the rest); the legs are re-solved with IK.  Returns
    (new world matrices or None if unchanged, channels, notes).
    """
    skel = model.skeleton
    feet_from = dict(feet_from or {})
    floors_given = floors is not None
    floors = {s: float(ground) for s in SIDES} | dict(floors or {})
    for s in SIDES:
        feet_from.setdefault(s, world if planted[s] else world_ahead)
    tol = FLOOR_TOL_M / model.metres_per_unit
    lift = {}
    for s in SIDES:
        off = floors[s] - float(model.foot_points(np.asarray(feet_from[s])[None])[s][0, :, 2].min())
        lowers = not planted[s] or floors_given      # a planted foot only onto a floor of its own
        lift[s] = off if ((off < -tol and lowers) or (off > tol and not planted[s])) else 0.0
    moved = [s for s in SIDES if not planted[s] or lift[s] != 0.0]
    if not moved:
        return None, channels, []
    rig = point_rig(model, world)
    src_pts = {s: (rig if feet_from[s] is world else point_rig(model, feet_from[s])) for s in SIDES}
    targets = {}
    for s in SIDES:
        a = src_pts[s].role_point(f"ankle_{s}")
        targets[s] = src_pts[s].positions[a] + np.array([0.0, 0.0, lift[s]])
        if place_xy and s in place_xy:
            targets[s][:2] = place_xy[s]
    offset = np.zeros(3)
    if not all(planted.values()):
        pel = rig.role_point("pelvis")
        path = (point_rig(model, world_ahead).positions[pel][None] if root_path is None
                else np.asarray(root_path, float))
        hips = {s: rig.positions[rig.role_point(f"hip_{s}")] for s in SIDES}
        reach = {s: float(sum(rig.leg_lengths[s])) for s in SIDES}
        offset = _root_offset(hips, targets, reach, path - rig.positions[pel][None])
    state = rig.evaluate(1, Moves(pelvis_offset=offset[None], ankle_targets={s: t[None] for s, t in
                                                                              targets.items()},
                                  fix_feet=True, keep_reach=True))
    ch = rig.to_channels(state, channels)
    # Each moved foot's bones take their source frame's orientations, on the new ankle (armature space).
    obj_inv = np.linalg.inv(np.asarray(skel.object_matrix, float))
    new_world = world_matrices(skel, ch)[0]
    mats = obj_inv[None] @ new_world
    bones = []
    for s in moved:
        ankle = skel.index(model.role_map[f"ankle_{s}"][0])
        sub = _subtree(skel, ankle)
        shift = np.eye(4)
        shift[:3, 3] = new_world[ankle, :3, 3] - feet_from[s][ankle, :3, 3]
        mats[sub] = obj_inv[None] @ (shift[None] @ feet_from[s][sub])
        bones.append(sub)
    sub_all = np.concatenate(bones)
    foot_ch = channels_from_pose_matrices(skel, mats[None], ch.frames, bones=sub_all)
    for a in ("location", "rotation", "scale"):
        getattr(ch, a)[:, sub_all] = getattr(foot_ch, a)[:, sub_all]
    notes = [f"put the {_side_name(s)} foot down flat at its landing ground position" for s in SIDES
             if not planted[s]]
    # (a planted foot lowered onto its floor is the III-B origination's routine, not a note: notes reach
    # the user as warnings)
    return world_matrices(skel, ch)[0], ch, notes


# ----------------------------------------------------------------------------------------------------
# One threat on one clip


@dataclass
class AnticipationPoses:
    """Every pose of one threat on one clip (Sections III-B to IV), with the frames they belong to."""

    impact_index: int                 # index into the clip's frames of the impact frame
    origination: PoseChannels         # both feet planted (Section III-B)
    sustained: SustainedResult        # rules + balance (Sections III-C, IV)
    startle: PoseChannels | None      # Section III-D (None when the threat has no startle)
    startle_index: int | None         # index of the mocap frame the startle is built on
    planted_at_impact: dict[str, bool]
    notes: list[str]
    lookahead: int                    # frames
    #: side -> index into the clip's frames whose foot pose that foot has in the origination and the
    #: sustained pose (:func:`foot_sources`: the impact frame for a planted foot, the look-ahead frame or
    #: the landing after it for a free one); the mocap's foot stands there from that frame on.
    feet_from: dict[str, int] = field(default_factory=dict)
    #: the free feet put down at their look-ahead position, the mocap landing them too far or too late
    #: (:func:`_stride_fallback`); their key's ground position is the mocap's on ``impact_index +
    #: lookahead``.
    placed_ahead: tuple[str, ...] = ()

    def report(self, model: RigModel) -> dict:
        out = self.sustained.report(model.metres_per_unit)
        out.update({"planted_at_impact": self.planted_at_impact, "notes": self.notes,
                    "lookahead_frames": self.lookahead,
                    "feet_from_index": {s: int(j) for s, j in self.feet_from.items()}})
        return out


def frame_channels(pose: PoseChannels, i: int) -> PoseChannels:
    """Frame ``i`` of ``pose`` as a one-frame :class:`PoseChannels`."""
    return PoseChannels(pose.frames[i:i + 1].copy(), pose.location[i:i + 1].copy(),
                        pose.rotation[i:i + 1].copy(), pose.scale[i:i + 1].copy())


def _low_enough(model: RigModel, world: np.ndarray, src: dict[str, int], planted: dict[str, np.ndarray],
                planted_fi: dict[str, bool], ahead: int, ground: float, fps: float) -> None:
    """A free foot the mocap has low at the look-ahead (within the planted-foot height of its floor,
    :data:`.contact.HEIGHT_TOL_M`) is put down there, not where it lands later (Section III-B: its
    look-ahead position projected onto the ground); ``src`` is updated in place."""
    free = [s for s in SIDES if not planted_fi[s] and src[s] != ahead]
    if not free:
        return
    pts = model.foot_points(world[ahead][None])
    floors = foot_floors(foot_points(world, model.skeleton, model.feet), planted, ground,
                         {s: ahead for s in SIDES}, fps)
    for s in free:
        if (pts[s][0, :, 2].min() - floors[s]) * model.metres_per_unit <= HEIGHT_TOL_M:
            src[s] = ahead


#: A free foot is put where the mocap lands it only if that is within this many leg lengths
#: (horizontally) of the other foot: a longer stance is no posture to stand in (a run's flight, a
#: missed landing); it is then put down at its look-ahead position (Section III-B's own rule).
STRIDE_MAX_LEGS: float = 1.0
#: ... and only if the mocap lands it within this time (s) of the look-ahead ("a moment later": a walk's
#: swing lands within 0.2 s of its middle); a foot that takes longer (a stance shuffle, a slow sneaking
#: step) would carry the body too far from the capture for the key: it is put down at its look-ahead
#: position too.
LANDING_SOON_S: float = 0.25


def _stride_fallback(model: RigModel, world: np.ndarray, src: dict[str, int], planted: dict[str, bool],
                     ahead: int, fps: float, notes: list[str]) -> dict[str, np.ndarray]:
    """Side -> the ankle's (X, Y) (2,) for a free foot whose landing (``src``) is further than
    :data:`STRIDE_MAX_LEGS` from the other foot, or later than :data:`LANDING_SOON_S` after the look-ahead
    where the leg reaches the floor under the look-ahead ankle (:data:`ROOT_REACH`: not a kick's extended
    leg, which waits for its landing): its look-ahead ground position (Section III-B), the sole as the
    mocap lands it."""
    out = {}
    for s in SIDES:
        o = "r" if s == "l" else "l"
        if planted[s] or src[s] == ahead:
            continue
        here = model.points(np.stack([world[src[s]], world[src[o]], world[ahead]]))
        leg = float(sum(point_rig(model, world[src[s]]).leg_lengths[s]))
        far = np.linalg.norm((here[f"ankle_{s}"][0] - here[f"ankle_{o}"][1])[:2]) > STRIDE_MAX_LEGS * leg
        # Late, and the leg reaches the floor under the look-ahead ankle (not a kick's extended leg).
        put = np.concatenate([here[f"ankle_{s}"][2][:2], here[f"ankle_{s}"][0][2:]])
        reach = np.linalg.norm(here[f"hip_{s}"][2] - put) <= ROOT_REACH * leg
        late = src[s] - ahead > LANDING_SOON_S * fps and reach
        if far or late:
            out[s] = here[f"ankle_{s}"][2][:2].copy()
            notes.append(f"the {_side_name(s)} foot lands {'too far ahead' if far else 'too late'}: it is "
                         "put down at its look-ahead position")
    return out


@single_blas_thread
def pelvis_budget_m(model: RigModel, world: np.ndarray, frames: np.ndarray, origination: np.ndarray,
                    start: float, sustain: float, fps: float) -> float:
    """How far (m) the balance may move the pelvis (Section IV) so that the synthesis (Section V-A) can
    take it there in the time the threat leaves: from scene frame ``start`` (the startle key, or the
    recognition) to the sustained key ``sustain``, an ease (peak speed 1.5 distance / time) adds at most
    :data:`PELVIS_EXTRA_FRACTION` of the capture's pelvis speed plus :data:`PELVIS_EXTRA_M_S` (issue
    11's speed bound), of which the origination pose's own offset from the capture there (its
    look-ahead, its feet put down) has taken its share.  A short TTC therefore gets a smaller shift of
    the hips, and the rest of Eq. (1) gives way (less brace, less lean); the bake's report says when the
    bound held the pelvis (``pelvis_budget_binding``).  Times are the phases' own (fractional frames,
    the capture's pelvis interpolated), so every frame rate gets the same budget."""
    mpu = model.metres_per_unit
    seconds = max(sustain - start, 1e-3 * fps) / fps
    lo = int(np.clip(np.searchsorted(frames, start, "right") - 1, 0, len(frames) - 1))
    hi = int(np.clip(np.searchsorted(frames, sustain, "left"), lo, len(frames) - 1))
    sel = np.arange(lo, hi + 1)
    path = model.points(world[sel])["pelvis"][:, :2] * mpu

    def at(f: float) -> np.ndarray:
        return np.array([np.interp(f, frames[sel], path[:, j]) for j in range(2)])

    v = float(np.linalg.norm(at(sustain) - at(start))) / seconds
    travel = PELVIS_BUDGET_SAFETY * (PELVIS_EXTRA_FRACTION * v + PELVIS_EXTRA_M_S) * seconds / 1.5
    own = model.points(origination[None])["pelvis"][0, :2] * mpu - at(sustain)
    return float(max(travel - np.linalg.norm(own), 0.0))


def anticipate(model: RigModel, pose: PoseChannels, world: np.ndarray, fps: float, threat: Threat,
               planted: dict[str, np.ndarray], ground: float, startle_delay_s: float = STARTLE_S,
               refuse: bool = False) -> AnticipationPoses:
    """The origination, startle and sustained poses of ``threat`` on a clip (Sections III-B to IV).

    Args:
        model: the rig model.
        pose: the clip's channels, every frame (F).
        world: (F, B, 4, 4) the clip's world matrices.
        fps: frames per second (look-ahead and startle timing are in seconds).
        threat: the threat; ``threat.impact_frame`` is a scene frame of ``pose.frames``.
        planted: side -> (F,) planted flags of the clip; ``ground``: floor height (world units).
        startle_delay_s: when the startle peaks after recognition (Section V-B: 130-180 ms); the startle
            pose is built on the mocap frame it is keyed on (Section III-D's "short lookahead" from
            recognition).
        refuse: raise :class:`AnticipationError` for an impact frame whose feet cannot be brought down
            (:func:`foot_sources`); otherwise such a foot is put down at its look-ahead position and
            the message is in the result's notes.
    """
    frames = np.asarray(pose.frames, float)
    fi = int(np.argmin(np.abs(frames - threat.impact_frame)))
    la = lookahead_frames(fps)
    ahead = min(fi + la, len(frames) - 1)
    planted_fi = {s: bool(planted[s][fi]) for s in SIDES}
    notes: list[str] = []
    src = foot_sources(planted, fi, ahead, fps, frames, strict=refuse, notes=notes)
    src = {s: j if j == fi or not planted[s][j] else flattest_frame(model, world, planted[s], j, s, fps)
           for s, j in src.items()}
    _low_enough(model, world, src, planted, planted_fi, ahead, ground, fps)
    place = _stride_fallback(model, world, src, planted_fi, ahead, fps, notes)
    ch = frame_channels(pose, fi)
    # The root moves as the mocap's does over the look-ahead, or on until the legs reach the feet.
    root_to = max([j for s, j in src.items() if not planted_fi[s] and s not in place] + [ahead])
    path = model.points(world[ahead:root_to + 1])["pelvis"]
    floors = foot_floors(foot_points(world, model.skeleton, model.feet), planted, ground, src, fps)
    new_world, ch, plant_notes = plant_feet(model, world[fi], world[ahead], ch, planted_fi, ground,
                                            {s: world[j] for s, j in src.items()}, path, floors, place)
    notes += plant_notes
    w_orig = world[fi] if new_world is None else new_world
    com_ahead = model.com(world[ahead][None])[0]
    si = None
    ttc = float(np.clip(threat.ttc, 0.25, 1.0))
    recognize = float(threat.impact_frame) - ttc * fps
    if threat.startle:
        # The startle is keyed where it peaks, 130-180 ms after recognition, and built on the mocap's
        # posture there: "following a short lookahead" (Section III-D) is the startle's own latency.
        key = startle_key(recognize, recognize + startle_delay_s * fps, fps)
        si = int(np.argmin(np.abs(frames - key)))
    # The pelvis reaches the sustained pose from the startle key (whose pelvis is the mocap's) or from
    # the recognition, in the time left before the impact.
    start = recognize + (startle_delay_s * fps if threat.startle else 0.0)
    budget = pelvis_budget_m(model, world, frames, w_orig, start, float(threat.impact_frame) - SLACK_S * fps,
                             fps)
    sustained = sustained_pose(model, w_orig, ch, threat, com_ahead, ground, pelvis_budget_m=budget)
    startle = None if si is None else startle_pose(model, world[si], frame_channels(pose, si), threat)
    return AnticipationPoses(impact_index=fi, origination=ch, sustained=sustained, startle=startle,
                             startle_index=si, planted_at_impact=planted_fi, notes=notes, lookahead=la,
                             feet_from=src, placed_ahead=tuple(sorted(place)))
