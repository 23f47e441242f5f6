"""The ragdoll of the dynamic response (Section V-C): bodies, joints, tension and contact accounting.

At the impact the character becomes a physically simulated body (Section V-C): started from the
anticipation (its pose and velocities), held by a joint-space controller, hit by the ball, simulated for
a delay and on until the contacts end.  This module is the pure part of that simulation; the Blender
rigid-body world that steps it is :mod:`..adapters.ragdoll`.

Bodies.  One body per mapped role of the paper's skeleton (Fig. 3) but the toes: pelvis, waist, back,
neck, head, clavicles, upper arms, forearms, hands, thighs, shins and feet.  Each is a capsule from its
joint to the next joint down its chain (the hand to its end, the foot from heel to toe tip, the head to
its top, the pelvis from the mid-hip point up), its radius a fraction of the stature, its frame's origin
at its centre of mass and its local Z along the capsule.  Masses come from de Leva (1996) through
:mod:`.body`: limb segments whole, with their centre of mass where the table puts it; the head + neck
segment split between the neck and head bodies by length; the trunk's three parts spread along the spine
polyline (uniform density within each part) and cut at the spine joints, each body's centre at the mean of
its share; each shoulder girdle (clavicle and scapula, which the table counts in the upper trunk) takes
:data:`SHOULDER_GIRDLE` of the upper trunk.  Everything here is in metres, kilograms and seconds.

Joints.  Each body is jointed to its parent's body at its own joint: the linear axes locked, the angular
ones limited around the pose the simulation starts from (the hinges, elbows and knees, to the anatomical
range of flexion, 0 to :data:`HINGE_FLEXION_MAX`) and sprung to that pose.  The springs are the paper's
joint-space controller; their gains are the "tension": a natural frequency ``w`` and damping ratio
``zeta`` make ``k = I w^2`` and ``c = 2 zeta I w`` per axis, with ``I`` the inertia the joint carries
about that axis (the bodies outboard of it; for a joint between a held foot and the trunk, the body it
holds up), so every joint responds alike whatever it carries.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import body
from .rig import RigModel
from .roles import HINGES, ROLE_PARENT
from .threat import GRAVITY_VECTOR, Threat
from .vec import affine_inverse, cross3, unit

#: The roles that get a body, parents before children (the toes ride the feet).
BODY_ROLES: tuple[str, ...] = (
    "pelvis", "waist", "back", "neck", "head",
    "clavicle_l", "shoulder_l", "elbow_l", "wrist_l", "clavicle_r", "shoulder_r", "elbow_r", "wrist_r",
    "hip_l", "knee_l", "ankle_l", "hip_r", "knee_r", "ankle_r",
)
#: The bodies that follow the animation throughout by default: the feet, planted.
PLANTED: tuple[str, ...] = ("ankle_l", "ankle_r")
#: Each body's capsule radius as a fraction of the stature (a 1.75 m adult: head 9.6 cm, chest 13 cm,
#: upper arm 4.4 cm, forearm 3.9 cm, hand 3.5 cm, thigh 7 cm, shin 5.3 cm).
RADIUS_OVER_HEIGHT: dict[str, float] = {
    "pelvis": 0.070, "waist": 0.068, "back": 0.075, "neck": 0.030, "head": 0.055,
    "clavicle": 0.025, "shoulder": 0.025, "elbow": 0.022, "wrist": 0.020,
    "hip": 0.040, "knee": 0.030, "ankle": 0.025,
}
#: Fraction of de Leva's upper-trunk mass in each shoulder girdle (clavicle and scapula): about 0.8 % of
#: the body mass per side, a modelling choice (the table has no girdle segment).
SHOULDER_GIRDLE: float = 0.05
#: Angular excursion limits (degrees) about the body's X, Y and Z (twist) axes from the starting pose.
LIMITS_DEG: dict[str, tuple[float, float, float]] = {
    "waist": (30.0, 30.0, 25.0), "back": (30.0, 30.0, 25.0), "neck": (40.0, 40.0, 45.0),
    "head": (40.0, 40.0, 45.0), "clavicle": (15.0, 15.0, 10.0), "shoulder": (80.0, 80.0, 60.0),
    "elbow": (0.0, 8.0, 45.0), "wrist": (60.0, 40.0, 20.0), "hip": (60.0, 40.0, 30.0),
    "knee": (0.0, 5.0, 10.0), "ankle": (30.0, 30.0, 15.0),
}
#: Anatomical range of flexion of the hinges (elbow about 145-150 deg, knee about 140-150 deg).
HINGE_FLEXION_MAX: float = math.radians(145.0)
#: Natural frequencies (Hz) of the joint springs at tension 0 and 1 (geometric in between).
FREQUENCY_RELAXED: float = 2.0
FREQUENCY_TENSE: float = 10.0
DAMPING_RATIO: float = 1.0
#: The tension schedule: tense for TENSE_S after the contact, then relaxing over RELAX_S to
#: RELAXED_FREQUENCY_FRACTION of the tense frequency (the stiffness then falls with its square).
TENSE_S: float = 0.075
RELAX_S: float = 0.10
RELAXED_FREQUENCY_FRACTION: float = 0.5
#: The ball counts as touching a body within this gap (m) of its capsule, or when its velocity departs
#: from free flight by more than CONTACT_DV_FRACTION of its speed between two frames.
TOUCH_GAP_M: float = 0.01
CONTACT_DV_FRACTION: float = 0.02


def _kind(role: str) -> str:
    return role[:-2] if role.endswith(("_l", "_r")) else role


def frequency_of(tension: float) -> float:
    """The springs' natural frequency (Hz) at ``tension`` (0 relaxed .. 1 tense), geometric in between."""
    if not (math.isfinite(tension) and 0.0 <= tension <= 1.0):
        raise ValueError(f"tension must be between 0 and 1, not {tension}")
    return FREQUENCY_RELAXED * (FREQUENCY_TENSE / FREQUENCY_RELAXED) ** float(tension)


def tension_schedule(tension: float, contact_s: float) -> list[tuple[float, float]]:
    """(time s from the switch to physics, angular frequency rad/s) keys of the controller's gains.

    Tense from the switch until :data:`TENSE_S` after the (predicted) contact at ``contact_s``, then
    relaxing linearly in frequency over :data:`RELAX_S` (Section V-C: the character braces for the hit and
    then gives way to it).
    """
    w = 2.0 * math.pi * frequency_of(tension)
    t1 = max(0.0, contact_s) + TENSE_S
    return [(0.0, w), (t1, w), (t1 + RELAX_S, w * RELAXED_FREQUENCY_FRACTION)]


def scheduled(key_frames: np.ndarray, keys: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """``keys`` (K, ...) given on ``key_frames`` (K,) (increasing) on each of ``frames`` (F,): linear between
    the keys, held before the first and after the last (the tension schedule's gains, frame by frame)."""
    kf = np.asarray(key_frames, float)
    f = np.asarray(frames, float)
    j = np.searchsorted(kf, f, side="right")
    lo, hi = np.clip(j - 1, 0, len(kf) - 1), np.clip(j, 0, len(kf) - 1)
    span = kf[hi] - kf[lo]
    u = np.where(span > 0.0, (f - kf[lo]) / np.where(span > 0.0, span, 1.0), 0.0)
    return keys[lo] + u.reshape((-1,) + (1,) * (keys.ndim - 1)) * (keys[hi] - keys[lo])


@dataclass
class Ragdoll:
    """The bodies and joints of a character at the pose the simulation starts from (metres, kg).

    Attributes:
        roles: (N,) each body's role.
        bones: (N,) index of the bone each body rides (the role's own bone).
        parents: (N,) parent body index, -1 for the root (the pelvis).
        mass: (N,) kg.
        radius: (N,) capsule radius, m.
        ends: (N, 2, 3) the capsule's two end points in the body's frame, m.
        inertia: (N, 3, 3) inertia tensor about the centre of mass in the body's frame, kg m^2.
        frame: (N, 4, 4) each body's world matrix at the start (origin at its centre of mass), m.
        offset: (N, 4, 4) each body's matrix in its bone's frame (bone matrices orthonormalised, in m).
        anchor: (N, 3) each body's joint with its parent in world space at the start, m (root: its COM).
        joint_basis: (N, 3, 3) columns: the joint's X, Y, Z axes in world space at the start.
        lower, upper: (N, 3) angular limits about those axes, rad.
        carried: (N, 3) inertia the joint carries about each axis, kg m^2 (see the module docstring).
        kinematic: (N,) bool, bodies that follow the animation throughout (the feet).
    """

    roles: list[str]
    bones: np.ndarray
    parents: np.ndarray
    mass: np.ndarray
    radius: np.ndarray
    ends: np.ndarray
    inertia: np.ndarray
    frame: np.ndarray
    offset: np.ndarray
    anchor: np.ndarray
    joint_basis: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    carried: np.ndarray
    kinematic: np.ndarray

    def __len__(self) -> int:
        return len(self.roles)

    def gains(self, omega: float, zeta: float = DAMPING_RATIO) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) angular stiffness ``I w^2`` (N m/rad) and damping ``2 zeta I w`` (N m s/rad) per axis."""
        return self.carried * omega ** 2, 2.0 * zeta * self.carried * omega

    def body_matrices(self, bone_world_m: np.ndarray) -> np.ndarray:
        """(F, N, 4, 4) body matrices carried by bone matrices (F, B, 4, 4) (orthonormal, metres)."""
        return bone_world_m[:, self.bones] @ self.offset[None]


def metric(world_units: np.ndarray, metres_per_unit: float) -> tuple[np.ndarray, np.ndarray]:
    """(orthonormal matrices with translations in metres, (..., 3) column scales) of world matrices."""
    w = np.array(world_units, float)
    scale = np.linalg.norm(w[..., :3, :3], axis=-2)
    w[..., :3, :3] /= np.where(scale == 0.0, 1.0, scale)[..., None, :]
    w[..., :3, 3] *= metres_per_unit
    return w, scale


def from_metric(world_m: np.ndarray, scale: np.ndarray, metres_per_unit: float) -> np.ndarray:
    """The inverse of :func:`metric`: world matrices in the rig's units, each bone's scale put back."""
    w = np.array(world_m, float)
    w[..., :3, :3] *= scale[..., None, :]
    w[..., :3, 3] /= metres_per_unit
    return w


def _arc(poly: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])


def _point_at(poly: np.ndarray, s: float) -> np.ndarray:
    """The point at arc length ``s`` along the polyline (V, 3)."""
    cum = _arc(poly)
    return np.array([np.interp(s, cum, poly[:, k]) for k in range(3)])


def _trunk_shares(poly: np.ndarray, cuts_s: np.ndarray, part_mass: np.ndarray,
                  spans: list[tuple[float, float]]) -> list[tuple[float, np.ndarray]]:
    """(mass, centre) of each arc-length span of the spine polyline: de Leva's trunk parts spread with
    uniform density between their cuts ``cuts_s`` (4,), each span's centre at the mean of its pieces."""
    out = []
    for a, b in spans:
        m_tot, acc = 0.0, np.zeros(3)
        for p in range(3):
            lo, hi = max(a, cuts_s[p]), min(b, cuts_s[p + 1])
            length = cuts_s[p + 1] - cuts_s[p]
            if hi > lo and length > 0:
                m = part_mass[p] * (hi - lo) / length
                m_tot += m
                acc += m * _point_at(poly, 0.5 * (lo + hi))
        centre = acc / m_tot if m_tot > 0 else _point_at(poly, 0.5 * (a + b))
        out.append((m_tot, centre))
    return out


def _body_parent(role: str, present: set[str]) -> str | None:
    p = ROLE_PARENT[role]
    while p is not None and p not in present:
        p = ROLE_PARENT[p]
    return p


def _cylinder_inertia(m: float, r: float, length: float) -> np.ndarray:
    """Inertia (3, 3) of a solid cylinder about its centre, axis local Z."""
    t = m * (3.0 * r * r + length * length) / 12.0
    return np.diag([t, t, 0.5 * m * r * r])


def _frame_from(com: np.ndarray, axis: np.ndarray, hint: np.ndarray) -> np.ndarray:
    z = unit(axis)
    x = hint - (hint @ z) * z
    if np.linalg.norm(x) < 1e-6:
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x = unit(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, cross3(z, x), z, com
    return m


def build(model: RigModel, world_units: np.ndarray, kinematic: Sequence[str] = PLANTED) -> Ragdoll:
    """The ragdoll of ``model`` at the pose ``world_units`` (B, 4, 4) bone world matrices in the rig's
    units (Section V-C; masses and centres from de Leva through :mod:`.body`).

    ``kinematic``: roles whose bodies follow the animation (the planted feet).
    """
    rm, skel, mpu, h = model.role_map, model.skeleton, model.metres_per_unit, model.height_m
    w_units = np.asarray(world_units, float)[None]
    bone_m, _scale = metric(w_units[0], mpu)
    pts = {k: v[0] * mpu for k, v in model.points(w_units).items()}
    present = {r for r in BODY_ROLES if rm.get(r)}
    roles = [r for r in BODY_ROLES if r in present]
    seg_mass = model.segment_masses()
    seg_com = {k: v[0] for k, v in body.segment_coms(pts, model.sex).items()}   # any unit: here metres

    # The spine: polyline top (neck, else head) down to the mid-hip point; the trunk parts' cuts on it.
    mid_hip = 0.5 * (pts["hip_l"] + pts["hip_r"])
    spine = [r for r in ("back", "waist", "pelvis") if r in present]
    top = "neck" if "neck" in present else "head"
    poly = np.array([pts[top]] + [pts[r] for r in spine] + [mid_hip])
    cum = _arc(poly)
    lengths = np.asarray(body.TRUNK_LENGTHS[model.sex], float)
    cuts_s = np.concatenate([[0.0], np.cumsum(lengths) / lengths.sum()]) * cum[-1]
    spans = [(cum[k], cum[k + 1]) for k in range(len(spine))]
    spans[-1] = (spans[-1][0], cum[-1])   # the pelvis body reaches the mid-hip point
    girdle = sum(SHOULDER_GIRDLE for r in ("clavicle_l", "clavicle_r") if r in present)
    part_mass = np.array([seg_mass[p] for p in body.TRUNK_PARTS])
    part_mass[0] *= 1.0 - girdle          # the girdles' share of the upper trunk
    shares = dict(zip(spine, _trunk_shares(poly, cuts_s, part_mass, spans), strict=True))
    girdle_mass = SHOULDER_GIRDLE * seg_mass["upper_trunk"]

    head_len = float(np.linalg.norm(pts["head_top"] - pts["head"]))
    neck_len = float(np.linalg.norm(pts["head"] - pts["neck"])) if "neck" in present else 0.0
    limb = {"shoulder": "upper_arm", "elbow": "forearm", "wrist": "hand", "hip": "thigh", "knee": "shank",
            "ankle": "foot"}
    ends_world: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    info: dict[str, tuple[float, np.ndarray]] = {}
    for r in roles:
        k, s = _kind(r), r[-1]
        if r in shares:
            i = spine.index(r)
            lo = poly[i + 1] if r != "pelvis" else mid_hip
            ends_world[r] = (lo, poly[i])
            info[r] = shares[r]
        elif r == "head":
            ends_world[r] = (pts["head"], pts["head_top"])
            m = seg_mass["head"] * head_len / (head_len + neck_len)
            info[r] = (m, 0.5 * (pts["head"] + pts["head_top"]))
        elif r == "neck":
            ends_world[r] = (pts["neck"], pts["head"])
            info[r] = (seg_mass["head"] * neck_len / (head_len + neck_len), 0.5 * (pts["neck"] + pts["head"]))
        elif k == "clavicle":
            ends_world[r] = (pts[r], pts[f"shoulder_{s}"])
            info[r] = (girdle_mass, 0.5 * (pts[r] + pts[f"shoulder_{s}"]))
        else:
            seg = f"{limb[k]}_{s}"
            a, b = body.LIMB_SEGMENTS[limb[k]]
            if k == "ankle":
                ends_world[r] = (pts[f"heel_{s}"], pts[f"toe_tip_{s}"])
            else:
                ends_world[r] = (pts[a.format(s=s)], pts[b.format(s=s)])
            info[r] = (seg_mass[seg], seg_com[seg])

    n = len(roles)
    bones = np.array([skel.index(rm[r][0]) for r in roles])
    parents = np.array([roles.index(p) if (p := _body_parent(r, present)) is not None else -1 for r in roles])
    mass = np.array([info[r][0] for r in roles])
    radius = np.array([RADIUS_OVER_HEIGHT[_kind(r)] * h for r in roles])
    frame = np.empty((n, 4, 4))
    ends = np.empty((n, 2, 3))
    inertia = np.empty((n, 3, 3))
    for i, r in enumerate(roles):
        a, b = ends_world[r]
        com = info[r][1]
        frame[i] = _frame_from(com, b - a, bone_m[bones[i], :3, 0])
        inv = affine_inverse(frame[i])
        ends[i] = [(inv @ np.append(p, 1.0))[:3] for p in (a, b)]
        inertia[i] = _cylinder_inertia(mass[i], radius[i], float(np.linalg.norm(b - a)) + radius[i])
    offset = affine_inverse(bone_m[bones]) @ frame

    # Joints: at the child's proximal end (its role's joint), axes from the child's frame; hinges about
    # the normal of the parent and child segments.
    anchor = np.empty((n, 3))
    basis = np.empty((n, 3, 3))
    lower = np.zeros((n, 3))
    upper = np.zeros((n, 3))
    for i, r in enumerate(roles):
        p = parents[i]
        anchor[i] = frame[i, :3, 3] if p < 0 else (pts[r] if _kind(r) != "pelvis" else mid_hip)
        z = frame[i, :3, 2]
        x = frame[i, :3, 0]
        if r in HINGES and p >= 0:
            zp = frame[p, :3, 2]
            nrm = cross3(zp, z)
            flex = math.atan2(float(np.linalg.norm(nrm)), float(zp @ z))
            if np.linalg.norm(nrm) > 1e-3:
                x = unit(nrm)
            else:   # straight: the bone's own X, Blender's bending axis
                x = unit(bone_m[bones[i], :3, 0] - (bone_m[bones[i], :3, 0] @ z) * z)
            lim = np.radians(LIMITS_DEG[_kind(r)])
            lower[i] = [-flex, -lim[1], -lim[2]]
            upper[i] = [max(0.0, HINGE_FLEXION_MAX - flex), lim[1], lim[2]]
        elif p >= 0:
            lim = np.radians(LIMITS_DEG[_kind(r)])
            lower[i], upper[i] = -lim, lim
        basis[i] = np.stack([x, cross3(z, x), z], axis=1)
    kin = np.array([r in set(kinematic) for r in roles])
    carried = _carried(parents, kin, mass, frame, inertia, anchor, basis)
    return Ragdoll(roles=roles, bones=bones, parents=parents, mass=mass, radius=radius, ends=ends,
                   inertia=inertia, frame=frame, offset=offset, anchor=anchor, joint_basis=basis,
                   lower=lower, upper=upper, carried=carried, kinematic=kin)


def _subtree(parents: np.ndarray, i: int) -> np.ndarray:
    inside = np.zeros(len(parents), bool)
    inside[i] = True
    for j in range(i + 1, len(parents)):   # parents come before children
        if parents[j] >= 0 and inside[parents[j]]:
            inside[j] = True
    return inside


def _carried(parents: np.ndarray, kin: np.ndarray, mass: np.ndarray, frame: np.ndarray, inertia: np.ndarray,
             anchor: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """(N, 3) the inertia each joint carries about its axes (see the module docstring).

    A joint whose child side holds no kinematic body carries its outboard bodies.  A joint on a chain
    down to a kinematic foot holds up the rest instead: every dynamic body outside the kinematic chains,
    plus its own chain's bodies above it, shared between the kinematic feet.
    """
    n = len(parents)
    out = np.zeros((n, 3))
    chains = [_subtree(parents, i) for i in range(n)]
    anchored = np.array([bool((chains[i] & kin).any()) for i in range(n)])
    n_anchor = max(1, int(kin.sum()))
    world_inertia = frame[:, :3, :3] @ inertia @ frame[:, :3, :3].transpose(0, 2, 1)
    com = frame[:, :3, 3]
    legs = [j for j in range(n) if anchored[j] and parents[j] >= 0 and parents[parents[j]] < 0]
    in_legs = np.zeros(n, bool)
    for j in legs:
        in_legs |= chains[j]
    for i in range(n):
        if parents[i] < 0:
            continue
        if not anchored[i]:
            sel, share = chains[i] & ~kin, 1.0
        else:
            leg = next(j for j in legs if chains[j][i])
            sel = ~kin & (~in_legs | (chains[leg] & ~chains[i]))
            share = 1.0 / n_anchor
        d = com[sel] - anchor[i]
        tensor = (world_inertia[sel] + mass[sel, None, None]
                  * (np.einsum("ni,ni->n", d, d)[:, None, None] * np.eye(3) - d[:, :, None] * d[:, None, :]))
        t = tensor.sum(axis=0) * share
        out[i] = np.einsum("ia,ij,ja->a", basis[i], t, basis[i])
    return out


# ---------------------------------------------------------------------------------------------------
# The ball
# ---------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Ball:
    """The threat as a rigid body (Section III-A): radius (m), mass (kg), and its centre (m, world axes)
    and velocity (m/s) at the impact frame."""

    radius: float
    mass: float
    position: np.ndarray
    velocity: np.ndarray

    def __post_init__(self) -> None:
        for name in ("radius", "mass"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"the ball's {name} must be positive, not {v}")
        for name in ("position", "velocity"):
            v = np.asarray(getattr(self, name), float).reshape(3)
            if not np.isfinite(v).all():
                raise ValueError(f"the ball's {name} must be finite, not {v}")
            object.__setattr__(self, name, v)

    @classmethod
    def of(cls, threat: Threat) -> Ball:
        """The ball of a :class:`.threat.Threat` (its collision point converted to metres)."""
        return cls(float(threat.radius), float(threat.mass), threat.collision_point_m, threat.velocity)

    def path(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T, 3) positions (m) and velocities (m/s) in free flight ``tau`` (T,) seconds after the impact
        frame (negative before it), under gravity (Section III-A's ballistic model)."""
        t = np.asarray(tau, float)[:, None]
        return (self.position + self.velocity * t + 0.5 * GRAVITY_VECTOR * t * t,
                self.velocity + GRAVITY_VECTOR * t)


def _segment_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Distance (...) from points ``p`` to segments ``a``-``b`` (..., 3)."""
    ab = b - a
    den = np.einsum("...i,...i->...", ab, ab)
    t = np.clip(np.einsum("...i,...i->...", p - a, ab) / np.where(den > 0, den, 1.0), 0.0, 1.0)
    return np.linalg.norm(a + t[..., None] * ab - p, axis=-1)


def surface_gaps(rag: Ragdoll, bodies: np.ndarray, centres: np.ndarray, ball_radius: float) -> np.ndarray:
    """(F, N) gap (m) between a ball of ``ball_radius`` at ``centres`` (F, 3) and each body's capsule
    (body matrices (F, N, 4, 4)); negative where they overlap."""
    ends = np.einsum("fnij,nkj->fnki", bodies[..., :3, :3], rag.ends) + bodies[:, :, None, :3, 3]
    d = _segment_distance(ends[:, :, 0], ends[:, :, 1], centres[:, None, :])
    return d - rag.radius[None] - ball_radius


def predict_contact(rag: Ragdoll, bodies: np.ndarray, ball: Ball, tau: np.ndarray,
                    samples: int = 8) -> float | None:
    """The first time (s after the impact frame) the ball in free flight touches a body following the
    animation, or None if it misses: the bodies (F, N, 4, 4) at times ``tau`` (F,), each interval
    sampled ``samples`` times (bodies held at its start: they move centimetres where the ball moves
    decimetres)."""
    for f in range(len(tau) - 1):
        t = np.linspace(tau[f], tau[f + 1], samples, endpoint=False)
        pos, _ = ball.path(t)
        gaps = surface_gaps(rag, np.repeat(bodies[f:f + 1], samples, axis=0), pos, ball.radius)
        hit = np.flatnonzero((gaps <= 0.0).any(axis=1))
        if len(hit):
            return float(t[hit[0]])
    return None


# ---------------------------------------------------------------------------------------------------
# What the simulation did
# ---------------------------------------------------------------------------------------------------

@dataclass
class Contact:
    """The ball's contact with the body over sampled frames (Section V-C).

    Attributes:
        frame: index of the first frame after which the ball was touched, None if never.
        body: index of the body it touched first (None without contact).
        release: index of the first frame, at least the delay after the contact, on which the ball is
            neither touching a body nor being deflected (None: still in contact at the end).
        impulse: (3,) the ball's momentum change over the contact beyond gravity's, N s.
    """

    frame: int | None
    body: int | None
    release: int | None
    impulse: np.ndarray


def _deflected(ball_pos: np.ndarray, fps: float, speed: float) -> np.ndarray:
    """(F,) whether the ball's velocity changed by more than free flight between frames f-1 and f."""
    out = np.zeros(len(ball_pos), bool)
    if len(ball_pos) < 3:
        return out
    v = np.diff(ball_pos, axis=0) * fps                       # v[k]: over (k, k+1]
    dv = np.linalg.norm(np.diff(v, axis=0) - GRAVITY_VECTOR / fps, axis=1)
    out[2:] = dv > CONTACT_DV_FRACTION * max(speed, 1.0)
    return out


def first_touched(rag: Ragdoll, bodies: np.ndarray, ball_pos: np.ndarray, ball_radius: float, fps: float,
                  f: int, samples: int = 16) -> int:
    """The body the ball met first on its way from frame ``f - 1`` towards frame ``f``: along its incoming
    velocity, the earliest body whose capsule it reaches (else the nearest one)."""
    v = (ball_pos[f - 1] - ball_pos[f - 2]) * fps if f >= 2 else (ball_pos[f] - ball_pos[f - 1]) * fps
    t = np.linspace(0.0, 1.0 / fps, samples)
    pos = ball_pos[f - 1] + v * t[:, None]
    w = np.linspace(0.0, 1.0, samples)[:, None, None, None]
    mats = (1.0 - w) * bodies[f - 1][None] + w * bodies[f][None]     # positions interpolated (axes ~ equal)
    gaps = surface_gaps(rag, mats, pos, ball_radius)
    hit = np.argwhere(gaps <= 0.0)
    if len(hit):
        first = hit[:, 0].min()
        row = gaps[first]
        return int(np.argmin(np.where(row <= 0.0, row, np.inf)))
    return int(np.argmin(gaps.min(axis=0)))


def _touching(rag: Ragdoll, bodies: np.ndarray, ball: Ball, ball_pos: np.ndarray,
              fps: float) -> tuple[np.ndarray, np.ndarray]:
    """((F,) whether the ball touches a body on each frame, (F,) its smallest gap to one, m)."""
    gaps = surface_gaps(rag, bodies, ball_pos, ball.radius).min(axis=1)
    defl = _deflected(ball_pos, fps, float(np.linalg.norm(ball.velocity)))
    return defl | (gaps <= TOUCH_GAP_M), gaps


def contact(rag: Ragdoll, bodies: np.ndarray, ball: Ball, ball_pos: np.ndarray, fps: float,
            delay_frames: int) -> Contact:
    """The contact and release of the ball with the bodies over simulated frames (body matrices
    (F, N, 4, 4) and ball centres (F, 3), metres): touched when the ball's flight is deflected or it lies
    within :data:`TOUCH_GAP_M` of a capsule; released on the first frame at least ``delay_frames`` after
    the contact that is neither (Section V-C: the simulation runs for the delay and on until the contacts
    end)."""
    touching, _gaps = _touching(rag, bodies, ball, ball_pos, fps)
    hits = np.flatnonzero(touching)
    if not len(hits):
        return Contact(None, None, None, np.zeros(3))
    c = int(hits[0])
    who = first_touched(rag, bodies, ball_pos, ball.radius, fps, max(c, 1))
    free = np.flatnonzero(~touching[c + max(1, delay_frames):]) + c + max(1, delay_frames)
    release = int(free[0]) if len(free) else None
    # Momentum: the velocity over the interval before the contact and over the last one (release or end).
    b0 = max(c - 1, 1)
    e = release if release is not None else len(ball_pos) - 1
    v0 = (ball_pos[b0] - ball_pos[b0 - 1]) * fps
    v1 = (ball_pos[e] - ball_pos[e - 1]) * fps
    impulse = ball.mass * (v1 - v0 - GRAVITY_VECTOR * (e - b0) / fps)
    return Contact(c, who, release, impulse)


def momentum(rag: Ragdoll, bodies: np.ndarray, fps: float) -> np.ndarray:
    """(F - 1, 3) linear momentum (N s) of the dynamic bodies over each frame interval, from their centres
    of mass (the bodies' origins)."""
    v = np.diff(bodies[:, :, :3, 3], axis=0) * fps
    dyn = ~rag.kinematic
    return np.einsum("n,fni->fi", rag.mass[dyn], v[:, dyn])


def peak_speeds(bodies: np.ndarray, fps: float) -> np.ndarray:
    """(N,) each body's highest centre-of-mass speed over the frames, m/s."""
    if len(bodies) < 2:
        return np.zeros(bodies.shape[1])
    return (np.linalg.norm(np.diff(bodies[:, :, :3, 3], axis=0), axis=-1) * fps).max(axis=0)


def _rotation_angle(r: np.ndarray) -> np.ndarray:
    tr = np.einsum("...ii->...", r)
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


def joint_angular_speeds(rag: Ragdoll, bodies: np.ndarray, fps: float) -> np.ndarray:
    """(F - 1, N) the speed (rad/s) of each joint's relative rotation, child body in parent body, between
    frames (0 for the root)."""
    p = np.where(rag.parents < 0, np.arange(len(rag)), rag.parents)
    rel = bodies[:, p, :3, :3].transpose(0, 1, 3, 2) @ bodies[:, :, :3, :3]
    step = rel[:-1].transpose(0, 1, 3, 2) @ rel[1:]
    out = _rotation_angle(step) * fps
    out[:, rag.parents < 0] = 0.0
    return out


def joint_gaps(rag: Ragdoll, bodies: np.ndarray) -> np.ndarray:
    """(F, N) distance (m) between each joint as its parent body carries it and as its child carries it
    (0 for the root): how far the solver lets the joints come apart."""
    out = np.zeros(bodies.shape[:2])
    for i in np.flatnonzero(rag.parents >= 0):
        p = rag.parents[i]
        a = np.append(rag.anchor[i], 1.0)
        in_p = affine_inverse(rag.frame[p]) @ a
        in_c = affine_inverse(rag.frame[i]) @ a
        out[:, i] = np.linalg.norm((bodies[:, p] @ in_p)[:, :3] - (bodies[:, i] @ in_c)[:, :3], axis=1)
    return out


def bone_world(rag: Ragdoll, bodies: np.ndarray, animated_m: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(F, B, 4, 4) bone matrices (orthonormal, metres) from simulated bodies (F, N, 4, 4): a bone with a
    body is the body's matrix times the inverse of its body-in-bone offset; any other bone rides its
    parent with its animated matrix relative to it (``animated_m`` (F, B, 4, 4) on the same frames), and
    a root without a body keeps its animation."""
    out = np.array(animated_m, float)
    own = np.full(out.shape[1], -1)
    own[rag.bones] = np.arange(len(rag))
    inv_offset = affine_inverse(rag.offset)
    for b in range(out.shape[1]):   # parents before children
        if own[b] >= 0:
            out[:, b] = bodies[:, own[b]] @ inv_offset[own[b]]
        elif parents[b] >= 0:
            p = parents[b]
            out[:, b] = out[:, p] @ affine_inverse(animated_m[:, p]) @ animated_m[:, b]
    return out


def may_stop(rag: Ragdoll, bodies: np.ndarray, ball: Ball, ball_pos: np.ndarray, fps: float,
             delay_frames: int) -> bool:
    """Whether a simulation stepped this far (body matrices (F, N, 4, 4), ball centres (F, 3), metres)
    may stop (Section V-C): the contacts have ended at least the delay after the first one (the release
    of :func:`contact`), or, untouched after the delay, the ball is moving away from every body."""
    delay = max(1, int(delay_frames))
    last = len(ball_pos) - 1
    if last < delay:
        return False
    touching, gaps = _touching(rag, bodies, ball, ball_pos, fps)
    hits = np.flatnonzero(touching)
    if not len(hits):
        return bool(gaps[-1] > gaps[-2])
    return last >= hits[0] + delay and not touching[-1]
