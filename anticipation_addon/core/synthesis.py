"""Motion synthesis: from the mocap to the startle, to the sustained pose, and back (Section V-A).

The anticipation is a displacement map over the moving mocap whose keys are the startle and sustained
poses (Fig. 6), blended with ease-in / ease-out weights:

* recognition -> startle -> sustained: each bone's rotation is the mocap's times a displacement slerped
  from the identity to the startle's displacement to the sustained pose's, so the blend passes the
  startle with the mocap's own velocity.  The sustained pose is then held, so on the way to it the
  mocap's clock slows to a stop (:func:`_time_warp`): the blend comes to rest on the key instead of
  stopping dead there (the knee snapped 2-11 degrees and a hand 0.9 degrees on that frame);
* sustained -> hold end: the sustained pose is held (no collision: about 1/3 s);
* hold end -> return: slerp from the sustained pose back to the moving mocap, equal to it at the return.

Then, on every frame of the window:

* the support foot (the planted foot nearest the ground-projected COM at recognition) is the root of
  the chain: the body is translated so that its support ankle follows its blended path (while the
  mocap has that foot in the air after the impact, the root passes to the other foot);
* the feet follow the mocap's feet in real time, displaced toward the keys (their contacts keep the
  mocap's timing), both locked as IK targets.  After the impact a foot planted in the held pose stays
  where it is until the mocap lifts that foot; then it takes on the mocap foot's motion, swings with
  it and lands where the mocap's foot lands (:func:`_follow_steps`), so neither foot slides when the
  mocap steps during the hold (CMU 131 re-plants the left foot 27 cm away 0.25 s after the impact).
  A foot the mocap lifts for good before the return is taken there by the return's blend;
* each hand moves on a straight point-to-point path between its positions at the ends of each blend
  segment (arm IK chains, Section V-A-1).  The elbow's swivel is the blended (displacement-mapped)
  arm's own, turned onto the straight path's shoulder-wrist axis (:func:`chain_pole`), so it is
  interpolated between the keys' and meets each key exactly; where the path passes close to the
  shoulder, the elbow leans toward the normal of the axis's sweep (:func:`_sweep_swivel`; the upper
  arm turned 40-150 degrees in a frame there) and the forearm's twist about its own axis is evened
  out over the segment (:func:`_even_forearm_twist`).  The knees follow the blended legs' swivel
  likewise, and a leg near full stretch is eased (:func:`_soft_reach_drop`);
* balance (Section V-A-2): ``COM_des`` is the keys' COMs blended as the poses are, kept inside the
  support polygon of the frame until the mocap first steps, and the pelvis is moved horizontally to put
  the COM there (``err_bal`` only), the legs being IK chains to the feet; all frames at once, by Newton
  steps on the mass fraction the pelvis carries, refined per frame by secants.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .anticipation import AnticipationPoses, clamp_into_polygon, com_weights, foot_point_indices
from .contact import polygon_margins, support_polygon
from .fk import world_matrices
from .pose import SIDES, PointRig, nearest_rotations
from .rig import RigModel
from .rotations import (
    matrices_to_quaternions,
    normalise_quaternions,
    quaternion_multiply,
    quaternions_to_matrices,
)
from .skeleton import PoseChannels
from .threads import single_blas_thread
from .timing import Timing, ease, startle_key
from .vec import affine_inverse, cross3, unit

#: Balance keeps COM_des this far (m) inside the frame's support polygon (the key poses, already
#: balanced with a larger margin, are left as they are).
SYNTH_MARGIN_M: float = 0.005
#: The balance correction fades in over this long after recognition and out before the return (s).
EDGE_S: float = 0.1
#: A foot point counts as on the ground within this height (m) of the floor.
CONTACT_HEIGHT_M: float = 0.03
#: The balance iteration stops when the COM is this close (m) to COM_des on every frame, or after this
#: many steps.
BALANCE_TOL_M: float = 3e-4
BALANCE_ITERATIONS: int = 6
#: A chain whose blended mid joint lies this close (fraction of the upper bone) to its root-end axis is
#: nearly straight: its swivel falls back on the keys' mid-joint directions, interpolated.
STRAIGHT_FRACTION: float = 1e-3
#: A hand path passing closer to the shoulder than these fractions of the arm's length has its elbow
#: turned (fully below the first, not at all above the second) toward the normal of the plane of the
#: shoulder and the path, where it can stay while the shoulder-wrist axis sweeps round.
PASS_NEAR: tuple[float, float] = (0.15, 0.5)
#: A leg stretched beyond the first fraction of its length is eased (the body let down) so that it never
#: stretches beyond the second: the knee does not snap straight.
SOFT_REACH: tuple[float, float] = (0.999, 0.9995)
#: How far (s) a change of the balance correction is spread either side.
SPREAD_S: float = 0.05

#: The kinds of key: the mocap moving in time, a displacement of it, or a pose held still.
MOCAP, DISPLACED, HELD = "mocap", "displaced", "held"
KEY_KIND: dict[str, str] = {"rec": MOCAP, "st": DISPLACED, "sus": HELD, "ret": MOCAP}


def _slerp_dirs(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(N, 3) unit directions spherically interpolated from ``a`` to ``b`` (N, 3) by ``w`` (N,)."""
    cos = np.clip(np.sum(a * b, axis=1), -1.0, 1.0)
    theta = np.arccos(cos)
    s = np.sin(theta)
    far = s < 1e-6
    wa = np.where(far, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(far, 1.0, s))
    wb = np.where(far, w, np.sin(w * theta) / np.where(far, 1.0, s))
    out = wa[:, None] * a + wb[:, None] * b
    n = np.linalg.norm(out, axis=1, keepdims=True)
    return np.where(n > 1e-9, out / np.maximum(n, 1e-12), a)


def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _unit_quaternions(q: np.ndarray) -> np.ndarray:
    """:func:`.rotations.normalise_quaternions` with fewer numpy calls (the same arithmetic)."""
    q = np.asarray(q, dtype=float)
    norm = np.sqrt(np.einsum("...i,...i->...", q, q))[..., None]
    if norm.min(initial=1.0) > 0.0:
        return q / norm
    return normalise_quaternions(q)


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions (..., 4) with weights broadcast over (...)."""
    q0 = _unit_quaternions(q0)
    q1 = _unit_quaternions(q1)
    dot = np.einsum("...i,...i->...", q0, q1)[..., None]
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    w = np.asarray(w, float)[..., None]
    theta = np.arccos(np.minimum(dot, 1.0))
    s = np.sin(theta)
    small = s < 1e-6
    if small.any():
        a = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(small, 1.0, s))
        b = np.where(small, w, np.sin(w * theta) / np.where(small, 1.0, s))
    else:
        a = np.sin((1.0 - w) * theta) / s
        b = np.sin(w * theta) / s
    return _unit_quaternions(a * q0 + b * q1)


def transport(v: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 3) vectors ``v`` turned by the shortest arc from unit directions ``a`` onto ``b`` (K, 3).

    ``R v = c v + k x v + k (k . v) / (1 + c)`` with ``k = a x b``, ``c = a . b``; rows whose
    directions are (nearly) opposite have no shortest arc and give zero.
    """
    k = cross3(a, b)
    c = np.sum(a * b, axis=1)
    ok = c > -1.0 + 1e-6
    den = np.where(ok, 1.0 + c, 1.0)
    out = c[:, None] * v + cross3(k, v) + k * (np.sum(k * v, axis=1) / den)[:, None]
    return np.where(ok[:, None], out, 0.0)


def chain_pole(root_b: np.ndarray, mid_b: np.ndarray, end_b: np.ndarray, root: np.ndarray,
               target: np.ndarray, fallback: np.ndarray, upper: float) -> np.ndarray:
    """(K, 3) pole of a two-bone chain re-solved from ``root`` to ``target`` (Section V-A-1).

    The blended chain's mid joint (``mid_b``) off its root-end axis, turned by the shortest arc from
    that axis onto the new root-target axis: the IK keeps the blended chain's swivel, so the elbow (the
    knee) turns with the displacement map and, on a key frame (where the blended chain is the key's and
    the target is the key's own), meets the key exactly.  A (nearly) straight blended chain has no
    swivel: ``fallback`` (unit directions) weighted by :data:`STRAIGHT_FRACTION` of the upper bone
    ``upper`` takes over there.
    """
    a = unit(end_b - root_b)
    b = unit(target - root)
    rel = mid_b - root_b
    off = rel - np.sum(rel * a, axis=1, keepdims=True) * a
    return transport(off, a, b) + (STRAIGHT_FRACTION * upper) * fallback


@dataclass
class Segment:
    """One blend segment between two key times (scene frames) and the kind of blend."""

    start: float
    end: float
    kind: str   # "to_startle", "to_sustained", "hold", "return"


@dataclass
class Synthesis:
    """The synthesised window and what the tests and the report look at."""

    frames: np.ndarray              # (W,) integer scene frames recognition..return
    pose: PoseChannels              # (W) the anticipation's channels on those frames
    timing: Timing
    support_side: str
    key_frames: dict[str, int]      # 'startle' / 'sustained' -> the integer frame its pose is keyed on
    com: np.ndarray                 # (W, 3) COM after balance (world units)
    com_des: np.ndarray             # (W, 3)
    margin_m: np.ndarray            # (W,) support margin of the COM after balance, metres
    feet: dict[str, np.ndarray] = field(default_factory=dict)   # side -> (W, K, 3) foot points after balance
    stats: dict[str, float] = field(default_factory=dict)


def _segments(t: Timing, startle_frame: float | None) -> list[Segment]:
    out = []
    if startle_frame is not None:
        out.append(Segment(t.recognize, startle_frame, "to_startle"))
        out.append(Segment(startle_frame, t.sustain, "to_sustained"))
    else:
        out.append(Segment(t.recognize, t.sustain, "to_sustained"))
    out.append(Segment(t.sustain, t.hold_end, "hold"))
    out.append(Segment(t.hold_end, t.ret, "return"))
    return out


def _phase(frames: np.ndarray, segs: list[Segment]) -> tuple[np.ndarray, np.ndarray]:
    """Segment index (W,) and eased weight (W,) of every frame."""
    idx = np.zeros(len(frames), int)
    w = np.zeros(len(frames))
    for i, sg in enumerate(segs):
        inside = (frames >= sg.start - 1e-9) & (frames <= sg.end + 1e-9)
        if i > 0:
            inside &= frames > segs[i - 1].end + 1e-9
        span = max(sg.end - sg.start, 1e-9)
        idx[inside] = i
        w[inside] = ease((frames[inside] - sg.start) / span)
    after = frames > segs[-1].end + 1e-9  # the whole frame after a fractional return: on the mocap
    idx[after] = len(segs) - 1
    w[after] = 1.0
    return idx, w


def _time_warp(frames: np.ndarray, segs: list[Segment]) -> np.ndarray:
    """(W,) the mocap's time (frames) that each window frame shows (Section V-A).

    The sustained pose is held: on the way to it the mocap's clock slows from its own pace to a stop
    (``tau' = 1 - s^2`` over the segment), so the displacement map comes to rest on the sustained key
    instead of stopping dead there; elsewhere each frame shows its own time.
    """
    out = frames.astype(float).copy()
    for sg in segs:
        if sg.kind == "to_sustained":
            span = max(sg.end - sg.start, 1e-9)
            m = (frames >= sg.start - 1e-9) & (frames <= sg.end + 1e-9)
            x = np.clip((frames[m] - sg.start) / span, 0.0, 1.0)
            out[m] = sg.start + span * (x - x ** 3 / 3.0)
    return out


def _sample(values: np.ndarray, at: np.ndarray, rotations: bool = False) -> np.ndarray:
    """``values`` (W, ...) of the window's frames at fractional window indices ``at`` (W,): linear
    between frames, or slerped for unit quaternions."""
    i0 = np.clip(np.floor(at).astype(int), 0, len(values) - 1)
    i1 = np.minimum(i0 + 1, len(values) - 1)
    f = at - i0
    if rotations:
        return slerp(values[i0], values[i1], np.broadcast_to(f.reshape((-1,) + (1,) * (values.ndim - 2)),
                                                             values.shape[:-1]))
    return values[i0] + f.reshape((-1,) + (1,) * (values.ndim - 1)) * (values[i1] - values[i0])


def _warped_blend(warped: np.ndarray, now: np.ndarray, disp: dict[str, np.ndarray], held: np.ndarray,
                  seg_idx: np.ndarray, w: np.ndarray, segs: list[Segment], ends_of: list[str],
                  rotations: bool = False) -> np.ndarray:
    """Every frame's value (W, ...) of the displacement map (Section V-A, Fig. 6).

    Toward the keys: the mocap in warped time (``warped``, :func:`_time_warp`) displaced by the keys'
    displacements ``disp`` (key -> its displacement from the mocap at the time its frame shows; none
    for the mocap keys) interpolated with the eased weights ``w``; the hold: ``held`` (one value, or
    one per frame); the return: from ``held`` to the mocap ``now``.  Points are added and interpolated
    linearly, unit quaternions (``rotations``) multiplied on the right and slerped.
    """
    out = np.empty_like(now)
    ident = np.zeros(now.shape[1:])
    if rotations:
        ident[..., 0] = 1.0
    for i, sg in enumerate(segs):
        m = seg_idx == i
        if not m.any():
            continue
        wm = w[m].reshape((-1,) + (1,) * (now.ndim - (2 if rotations else 1)))
        h = held[m] if np.ndim(held) == now.ndim else np.broadcast_to(held, now[m].shape)
        if sg.kind == "hold":
            out[m] = h
        elif sg.kind == "return":
            out[m] = slerp(h, now[m], np.broadcast_to(wm, now[m].shape[:-1])) if rotations else \
                h + wm * (now[m] - h)
        else:
            da = disp.get(ends_of[i], ident)
            db = disp.get(ends_of[i + 1], ident)
            if rotations:
                shape = now[m].shape
                d = slerp(np.broadcast_to(da, shape), np.broadcast_to(db, shape),
                          np.broadcast_to(wm, shape[:-1]))
                out[m] = quaternion_multiply(warped[m], d)
            else:
                out[m] = warped[m] + da + wm * (db - da)
    return out


def _foot_track(seg_idx: np.ndarray, w: np.ndarray, segs: list[Segment], ends_of: list[str],
                moc: np.ndarray, keys: dict[str, np.ndarray], key_index: dict[str, int],
                rotations: bool = False) -> np.ndarray:
    """A foot's blend (W, ...) from the track of each segment's first key to its last's (Section V-A).

    The feet follow the mocap in real time, so that their contacts keep the mocap's timing: each key
    is a track (:data:`KEY_KIND`), except that the sustained key ends the approach as a displacement
    of the mocap (and is held from there).  ``moc`` (W, ...) is the mocap foot's value on every frame
    of the window (points, or unit quaternions with ``rotations``: slerped, and displaced by right
    multiplication), ``keys`` each key's value and ``key_index`` the window index of each key's frame.
    """
    def track(name: str, kind: str, m: np.ndarray) -> np.ndarray:
        if kind == MOCAP:
            return moc[m]
        if kind == DISPLACED:
            at = moc[key_index[name]]
            if rotations:
                return quaternion_multiply(moc[m], quaternion_multiply(quat_conj(at), keys[name]))
            return moc[m] + (keys[name] - at)
        return np.broadcast_to(keys[name], moc[m].shape)

    out = np.empty_like(moc)
    for i, sg in enumerate(segs):
        m = seg_idx == i
        if not m.any():
            continue
        names = (ends_of[i], ends_of[i + 1])
        approach = sg.kind in ("to_startle", "to_sustained")
        ka, kb = (DISPLACED if approach and n == "sus" else KEY_KIND[n] for n in names)
        a, b = track(names[0], ka, m), track(names[1], kb, m)
        if rotations:
            out[m] = slerp(a, b, np.broadcast_to(w[m].reshape((-1,) + (1,) * (moc.ndim - 2)), a.shape[:-1]))
        else:
            out[m] = a + w[m].reshape((-1,) + (1,) * (moc.ndim - 1)) * (b - a)
    return out


@dataclass
class _Step:
    """A foot's first step after the impact: the impact (``imp``), the mocap foot's last planted frame
    before its flight (``a0``) and its landing (``b``), window indices; ``rho`` (W,) eases in from the
    impact to the lift-off, ``e`` (W,) out over the flight."""

    imp: int
    a0: int
    b: int
    rho: np.ndarray
    e: np.ndarray


def _step_of(planted: np.ndarray, impact: int) -> _Step | None:
    """The mocap's first step (lift-off after window index ``impact``, ``planted`` (W,) flags) if it
    lands before the window's last frame."""
    n = len(planted)
    lift = np.flatnonzero(planted[impact:n - 1] & ~planted[impact + 1:n])
    if len(lift) == 0:
        return None
    a0 = impact + int(lift[0])
    land = np.flatnonzero(planted[a0 + 1:])
    if len(land) == 0 or a0 + 1 + int(land[0]) >= n - 1:
        return None     # the mocap's foot lands after the return: the return's blend takes it there
    b = a0 + 1 + int(land[0])
    idx = np.arange(n)
    rho = ease((idx - impact) / max(a0 - impact, 1)) if a0 > impact else (idx >= impact).astype(float)
    return _Step(impact, a0, b, rho, ease((idx - a0) / max(b - a0, 1)))


def _follow_steps(path: np.ndarray, moc: np.ndarray, held: np.ndarray, step: _Step | None,
                  w_ret: np.ndarray, hold_from: int, rotations: bool = False) -> np.ndarray:
    """A foot's track (W, 3) or (W, 4) that does not slide when the mocap steps after the impact (V-A).

    From the sustained key (window index ``hold_from``) through the impact the foot stays ``held`` (its
    sustained position or orientation).  If the mocap then steps (``step``), the foot takes on the
    motion of the mocap's foot since the impact (its heel rising, eased in up to the lift-off), swings
    with it, its offset from it easing out over the mocap's flight, lands where the mocap's foot lands
    and follows it from there.  ``w_ret`` (W,) is the return's blend weight (0 in the hold): the
    result is blended to the mocap ``moc`` by it, as ``path`` (the plain blend, kept when the mocap does
    not step) is.
    """
    if step is None:
        return path
    n = len(path)
    imp, a0 = step.imp, step.a0
    pre = np.arange(n) <= a0
    if rotations:
        moved = quaternion_multiply(moc, quat_conj(moc[imp]))           # the mocap foot's turn since imp
        ident = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), moc.shape)
        early = quaternion_multiply(slerp(ident, moved, step.rho), np.broadcast_to(held, moc.shape))
        off = quaternion_multiply(quat_conj(moc[imp]), held)
        late = quaternion_multiply(moc, slerp(np.broadcast_to(off, moc.shape), ident, step.e))
    else:
        early = held + step.rho[:, None] * (moc - moc[imp])
        late = moc + (1.0 - step.e)[:, None] * (held - moc[imp])
    hold = np.where(pre.reshape((-1,) + (1,) * (moc.ndim - 1)), early, late)
    out = path.copy()
    h, mo, wr = hold[hold_from:], moc[hold_from:], w_ret[hold_from:]
    out[hold_from:] = slerp(h, mo, wr) if rotations else h + wr[:, None] * (mo - h)
    return out


def _stance_weight(planted: np.ndarray, impact: int, ramp: int) -> np.ndarray:
    """(W,) how much a foot roots the body: 1 while the mocap's foot is planted, 0 while it is in the air
    after window index ``impact``, eased over ``ramp`` frames before a lift-off and after a landing."""
    air = ~planted
    air[:impact + 1] = False
    if not air.any():
        return np.ones(len(planted))
    idx = np.arange(len(planted))
    flying = idx[air]
    gap = np.abs(idx[:, None] - flying[None, :]).min(axis=1)
    return ease(gap / ramp)


def _sweep_swivel(root: np.ndarray, target: np.ndarray, seg_idx: np.ndarray, w: np.ndarray,
                  reach: float) -> tuple[np.ndarray, np.ndarray, list[tuple[np.ndarray, int]]]:
    """Where the elbow turns to while a hand passes its shoulder on a straight path (Section V-A-1).

    On a straight path passing the shoulder (``root`` (W, 3)) at a distance ``delta``, the
    shoulder-wrist axis sweeps round the normal of the plane of the shoulder and the path, fastest where
    the hand passes closest: an elbow off that normal sweeps round with it (the upper arm turned 40-150
    degrees in one frame), an elbow along it need not move.  Returns (W,) weights, (W, 3) unit normals
    (perpendicular to the axis) and, per segment concerned, its frames and the index (into them) of
    its closest pass.  The weight grows as ``delta / reach`` falls through :data:`PASS_NEAR` and is
    ``4 w (1 - w)`` of that over the segment: nothing on the keys.
    """
    n = len(root)
    weight = np.zeros(n)
    normal = np.zeros((n, 3))
    passes = []
    for i in np.unique(seg_idx):
        m = np.flatnonzero(seg_idx == i)
        if len(m) < 3:
            continue
        line = target[m[-1]] - target[m[0]]
        if np.linalg.norm(line) < 1e-9 * reach:
            continue
        axis = target[m] - root[m]
        c = int(np.argmin(np.linalg.norm(axis, axis=1)))
        delta = np.linalg.norm(np.cross(axis[c], line)) / np.linalg.norm(line)
        amount = float(ease((PASS_NEAR[1] - delta / reach) / (PASS_NEAR[1] - PASS_NEAR[0])))
        if amount <= 0.0:
            continue
        nrm = cross3(axis, np.broadcast_to(line, axis.shape))
        normal[m] = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        weight[m] = amount * 4.0 * w[m] * (1.0 - w[m])
        passes.append((m, c))
    return weight, normal, passes


def _lean_elbow(pole: np.ndarray, axis: np.ndarray, sweep: tuple) -> np.ndarray:
    """The poles (W, 3) turned about the shoulder-wrist ``axis`` (W, 3, unit) toward the sweep normals of
    :func:`_sweep_swivel` by its weights, on the side the elbow leans to where the hand passes closest
    (angles unwrapped from there along the segment, so the turn never jumps)."""
    weight, normal, passes = sweep
    if not passes:
        return pole
    o = pole - np.sum(pole * axis, axis=1, keepdims=True) * axis
    o = unit(o)
    out = pole.copy()
    for m, c in passes:
        nm = normal[m]
        ang = np.arctan2(np.sum(cross3(o[m], nm) * axis[m], axis=1), np.sum(o[m] * nm, axis=1))
        if abs(ang[c]) > np.pi / 2:
            ang = np.arctan2(np.sum(cross3(o[m], -nm) * axis[m], axis=1), np.sum(o[m] * -nm, axis=1))
        ang = np.concatenate([np.unwrap(ang[:c + 1][::-1])[::-1][:-1], np.unwrap(ang[c:])])
        out[m] = _rotate_about(o[m], axis[m], weight[m] * ang)
    return out


def _rotate_about(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(K, 3) vectors ``v`` turned by ``angle`` (K,) about the unit ``axis`` (K, 3) (Rodrigues)."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return v * c + cross3(axis, v) * s + axis * (np.sum(axis * v, axis=1, keepdims=True) * (1.0 - c))


def _soft_reach_drop(hip: np.ndarray, ankle: np.ndarray, length: float) -> np.ndarray:
    """(W,) how far to lower a hip (W, 3) above its ankle (W, 3) for a leg of ``length`` (SOFT_REACH)."""
    d = hip - ankle
    dist = np.linalg.norm(d, axis=1)
    lo, hi = SOFT_REACH[0] * length, SOFT_REACH[1] * length
    band = 2.0 * (hi - lo)
    excess = np.maximum(dist - lo, 0.0)
    ease_out = np.where(excess <= band, excess ** 2 / (2.0 * band), excess - band / 2.0)
    want = dist - ease_out
    horiz2 = d[:, 0] ** 2 + d[:, 1] ** 2
    top = np.sqrt(np.maximum(want ** 2 - horiz2, 0.0))
    return np.where(excess > 0, np.maximum(d[:, 2] - top, 0.0), 0.0)


def _spread(corr: np.ndarray, radius: int) -> np.ndarray:
    """(W, 2) corrections with each component replaced by the largest (in size) within ``radius``
    frames, then smoothed by a moving average of the same radius: at least as large as the original
    near its peaks, and without steps."""
    n = len(corr)
    if n < 2:
        return corr
    pad = np.pad(corr, ((radius, radius), (0, 0)), mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * radius + 1, axis=0)     # (W, 2, 2r+1)
    pick = np.take_along_axis(win, np.abs(win).argmax(axis=2)[..., None], axis=2)[..., 0]
    pad = np.pad(pick, ((radius, radius), (0, 0)), mode="edge")
    kernel = np.ones(2 * radius + 1) / (2 * radius + 1)
    return np.stack([np.convolve(pad[:, j], kernel, mode="valid") for j in range(corr.shape[1])], axis=1)


def _even_forearm_twist(rig: PointRig, state, side: str, seg_idx: np.ndarray, w: np.ndarray) -> None:
    """Even out the twist of a re-solved forearm about its own axis in ``state`` (Section V-A-1).

    The arm's IK turns the upper arm and then the forearm onto their new directions by shortest arcs;
    that leaves the forearm's twist about its own axis (relative to the upper arm) to chance: where the
    arm's plane turns fast (a hand passing close to the shoulder) it twists 20 degrees in a frame and
    back.  Within each blend segment the forearm is turned about its axis so that its twist changes
    evenly with the segment's eased weight ``w`` (W,) instead: by the twist the IK gives it over the
    whole segment, spread like the blend.  Its direction, and everything on the keys (the segment
    ends), stay as they are; the hand turns with it.
    """
    upper, fore, hand = rig.arm[side]
    parent = int(rig.skel.parents[fore])
    if parent not in rig.slot:
        return
    worlds = rig.worlds if len(rig.worlds) == len(state.points) else rig.worlds[[0]]
    par = _unit_columns(state.deltas[:, rig.slot[parent]] @ worlds[:, parent, :3, :3])
    cur = _unit_columns(state.deltas[:, rig.slot[fore]] @ worlds[:, fore, :3, :3])
    local = matrices_to_quaternions(np.transpose(par, (0, 2, 1)) @ cur)
    step = quaternion_multiply(quat_conj(local[:-1]), local[1:])
    step = np.where(step[:, :1] < 0, -step, step)
    twist = np.concatenate([[0.0], 2.0 * np.arctan2(step[:, 2], step[:, 0])])    # about the bone's Y
    twist = (twist + np.pi) % (2.0 * np.pi) - np.pi
    turn = np.zeros(len(local))
    for i in np.unique(seg_idx):
        m = np.flatnonzero(seg_idx == i)
        total = np.cumsum(twist[m])
        net = (total[-1] + np.pi) % (2.0 * np.pi) - np.pi      # the least twist from key to key
        turn[m] = w[m] * net - total
    if not np.any(np.abs(turn) > 1e-9):
        return
    q_turn = np.zeros((len(turn), 4))
    q_turn[:, 0], q_turn[:, 2] = np.cos(turn / 2.0), np.sin(turn / 2.0)
    new = par @ quaternions_to_matrices(quaternion_multiply(local, q_turn))
    fix = new @ np.transpose(cur, (0, 2, 1))            # a turn about the forearm's axis, in world
    state.deltas[:, rig.sub[fore]] = fix[:, None] @ state.deltas[:, rig.sub[fore]]
    elbow = state.points[:, rig.head_point(fore)][:, None]
    m = rig.moved[fore]
    state.points[:, m] = elbow + np.einsum("kij,knj->kni", fix, state.points[:, m] - elbow)


def _unit_columns(m: np.ndarray) -> np.ndarray:
    """3x3 matrices (..., 3, 3) made rotations: unit columns for a uniformly scaled rotation, the nearest
    rotation (polar decomposition) where the columns are not orthogonal (a non-uniformly scaled object)."""
    u = m / np.linalg.norm(m, axis=-2, keepdims=True)
    gram = np.swapaxes(u, -1, -2) @ u
    if np.allclose(gram, np.eye(3), atol=1e-9):
        return u
    return nearest_rotations(m.reshape(-1, 3, 3)).reshape(m.shape)


def _hang_foot(rig: PointRig, state, side: str, amount: np.ndarray) -> None:
    """Turn the foot of ``side`` (and what it carries) in ``state`` by ``amount`` (K,) of its shin's
    turn, about the ankle: 0 keeps the foot's world orientation (a planted foot), 1 keeps its angle to
    the shin (a foot in the air)."""
    if not np.any(amount > 0):
        return
    _, shin, foot = rig.leg[side]
    d_shin = state.deltas[:, rig.slot[shin]]
    ident = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), (len(amount), 4))
    turn = quaternions_to_matrices(slerp(ident, matrices_to_quaternions(d_shin), amount))
    sub = rig.sub[foot]
    state.deltas[:, sub] = turn[:, None] @ state.deltas[:, sub]
    mask = rig.foot_mask[side]
    ankle = state.points[:, rig.head_point(foot)][:, None]
    state.points[:, mask] = ankle + np.einsum("kij,knj->kni", turn, state.points[:, mask] - ankle)


def _arm_rotations(obj_inv: np.ndarray, world: np.ndarray) -> np.ndarray:
    """(F, 4) armature-space rotations (unit quaternions) of bone world matrices (F, 4, 4)."""
    m = obj_inv[:3, :3] @ world[:, :3, :3]
    return matrices_to_quaternions(m / np.linalg.norm(m, axis=1, keepdims=True))


def _orient_subtree(world: np.ndarray, skel, bone: int, rot: np.ndarray, obj: np.ndarray,
                    obj_inv: np.ndarray) -> None:
    """Turn bone ``bone`` and everything it carries about its head so that the bone's armature-space
    orientation becomes ``rot`` (F, 3, 3); ``world`` (F, B, 4, 4) is changed in place."""
    arm = obj_inv @ world[:, bone]
    cur = arm[:, :3, :3] / np.linalg.norm(arm[:, :3, :3], axis=1, keepdims=True)
    g = rot @ np.transpose(cur, (0, 2, 1))
    head = arm[:, :3, 3]
    x = np.broadcast_to(np.eye(4), (len(world), 4, 4)).copy()
    x[:, :3, :3] = g
    x[:, :3, 3] = head - np.einsum("fij,fj->fi", g, head)
    x = obj @ x @ obj_inv
    sub = [bone] + [b for b in range(len(skel)) if bone in skel.ancestors(b)]
    world[:, sub] = x[:, None] @ world[:, sub]


@single_blas_thread
def synthesize(model: RigModel, clip: PoseChannels, world: np.ndarray, fps: float, poses: AnticipationPoses,
               t: Timing, planted: dict[str, np.ndarray], ground: float) -> Synthesis:
    """The anticipation's channels on every frame from recognition to return (Section V-A).

    Args:
        model: the rig model.
        clip: the clip's channels (every frame); ``world``: its (F, B, 4, 4) world matrices.
        fps: frames per second.
        poses: the key poses (:func:`.anticipation.anticipate`).
        t: the timing (:func:`.timing.timing`).
        planted: side -> (F,) planted flags of the clip; ``ground``: floor height (world units).
    """
    skel = model.skeleton
    mpu = model.metres_per_unit
    frames_all = np.asarray(clip.frames, float)
    lo, hi = t.window
    sel = np.flatnonzero((frames_all >= lo - 1e-6) & (frames_all <= hi + 1e-6))
    if len(sel) < 2:
        raise ValueError(f"the clip has no frames between recognition ({t.recognize:.1f}) and return "
                         f"({t.ret:.1f})")
    frames = frames_all[sel]
    k = len(frames)
    win_world = world[sel]

    def index_of(frame: float) -> int:
        return int(np.argmin(np.abs(frames_all - frame)))

    # Key frames: the poses are keyed on whole frames.
    i_p = index_of(round(t.sustain))
    key_frames = {"sustained": int(round(frames_all[i_p]))}
    startle_frame = None
    i_s = None
    if poses.startle is not None and t.startle is not None:
        i_s = index_of(startle_key(t.recognize, t.startle, t.fps))
        if frames_all[i_s] < frames_all[i_p]:
            startle_frame = float(frames_all[i_s])
            key_frames["startle"] = int(round(startle_frame))
        else:
            i_s = None
    segs = _segments(t, startle_frame)
    segs[-2].start = segs[-3].end = float(frames_all[i_p])  # the hold starts on the sustained key
    seg_idx, w = _phase(frames, segs)
    kinds = np.array([segs[i].kind for i in seg_idx])
    ends_of = ["rec", "st", "sus", "sus", "ret"] if i_s is not None else ["rec", "sus", "sus", "ret"]
    key_index = {"rec": 0, "sus": _local(frames, i_p, frames_all), "ret": k - 1}
    if i_s is not None:
        key_index["st"] = _local(frames, i_s, frames_all)
    k_sus = key_index["sus"]
    k_impact = int(np.clip(np.searchsorted(frames, t.impact - 1e-6), 0, k - 1))
    w_ret = np.where(kinds == "return", w, 0.0)
    flags = {s: np.asarray(planted[s][sel], bool) for s in SIDES}
    steps = {s: _step_of(flags[s], k_impact) for s in SIDES}
    stance = {s: _stance_weight(flags[s], k_impact, max(1, int(round(EDGE_S * fps)))) for s in SIDES}

    # ---- 1. Rotations and locations: the mocap in warped time, displaced toward the keys.
    q_clip = normalise_quaternions(clip.rotation[sel])     # (W, B, 4)
    l_clip = clip.location[sel]
    sus = poses.sustained.pose
    key_rot = {"sus": sus.rotation[0]}
    key_loc = {"sus": sus.location[0]}
    key_world = {"sus": world_matrices(skel, sus)[0]}
    if i_s is not None:
        key_rot["st"] = poses.startle.rotation[0]
        key_loc["st"] = poses.startle.location[0]
        key_world["st"] = world_matrices(skel, poses.startle)[0]
    wi = np.interp(_time_warp(frames, segs), frames, np.arange(k))   # window index of the warped time
    base = {n: np.array([wi[key_index[n]]]) for n in key_rot}         # ... on each key's frame
    disp_rot = {n: quaternion_multiply(quat_conj(_sample(q_clip, base[n], True)[0]), q)
                for n, q in key_rot.items()}
    disp_loc = {n: v - _sample(l_clip, base[n])[0] for n, v in key_loc.items()}
    rot = _warped_blend(_sample(q_clip, wi, True), q_clip, disp_rot, key_rot["sus"], seg_idx, w, segs,
                        ends_of, True)
    loc = _warped_blend(_sample(l_clip, wi), l_clip, disp_loc, key_loc["sus"], seg_idx, w, segs, ends_of)
    # The feet: the bones below the ankle by their local rotations, the ankle bone by its orientation
    # (which the legs' IK keeps), set after the blended pose's forward kinematics.
    for s in SIDES:
        for b in [skel.index(n) for n in model.role_map.get(f"toe_{s}") or []]:
            qb = _foot_track(seg_idx, w, segs, ends_of, q_clip[:, b], {n: q[b] for n, q in key_rot.items()},
                             key_index, rotations=True)
            rot[:, b] = _follow_steps(qb, q_clip[:, b], key_rot["sus"][b], steps[s], w_ret, k_sus, True)
    blended = PoseChannels(frames.copy(), loc, normalise_quaternions(rot), clip.scale[sel].copy())
    bworld = world_matrices(skel, blended)
    obj = skel.object_matrix
    obj_inv = affine_inverse(obj)
    for s in SIDES:
        b = skel.index(model.role_map[f"ankle_{s}"][0])
        moc_q = _arm_rotations(obj_inv, win_world[:, b])
        keys_q = {n: _arm_rotations(obj_inv, wm[None, b])[0] for n, wm in key_world.items()}
        qa = _foot_track(seg_idx, w, segs, ends_of, moc_q, keys_q, key_index, rotations=True)
        qa = _follow_steps(qa, moc_q, keys_q["sus"], steps[s], w_ret, k_sus, True)
        _orient_subtree(bworld, skel, b, quaternions_to_matrices(qa), obj, obj_inv)

    # ---- 2. The points of the blended pose, of the mocap and of the keys.
    rig = PointRig(skel, model.role_map, bworld, model.point_rig_attachments(bworld[0]))
    rig.frame_positions[:] = _frame_points(rig, model, bworld)   # attached points ride their bones
    rig.positions = rig.frame_positions[0]
    bpts = rig.frame_positions
    moc_pts = _frame_points(rig, model, win_world)
    # The mocap keys are the mocap at the (fractional) recognition and return times.
    before = _frame_points(rig, model, world[max(sel[0] - 1, 0)][None])[0]
    f_rec = float(np.clip(t.recognize - frames[0] + 1.0, 0.0, 1.0))     # 1: on the window's first frame
    f_ret = float(np.interp(t.ret, frames, np.arange(k)))
    key_pts = {"rec": before + f_rec * (moc_pts[0] - before), "ret": _sample(moc_pts, np.array([f_ret]))[0]}
    key_pts.update({n: _frame_points(rig, model, wm[None])[0] for n, wm in key_world.items()})
    weights = com_weights(rig, model)
    fidx = foot_point_indices(rig)
    after = frames > t.ret + 1e-9                 # a whole frame after a fractional return: the mocap

    # Support foot: the planted foot nearest the projected COM at recognition.
    com_rec = weights @ key_pts["rec"]
    dist = {}
    for s in SIDES:
        a = key_pts["rec"][rig.role_point(f"ankle_{s}")]
        dist[s] = np.linalg.norm((a - com_rec)[:2]) - (1e3 if planted[s][sel[0]] else 0.0)
    support = min(dist, key=dist.get)
    other = "r" if support == "l" else "l"

    # Blended paths: every point displaced from the mocap toward the keys as the pose is (the body's
    # root and COM_des); the ankles as the feet are; straight lines between the keys for the wrists.
    disp_pts = {n: key_pts[n] - _sample(moc_pts, base[n])[0] for n in base}
    paths = _warped_blend(_sample(moc_pts, wi), moc_pts, disp_pts, key_pts["sus"], seg_idx, w, segs, ends_of)
    ankle_t = {}
    for s in SIDES:
        a = rig.role_point(f"ankle_{s}")
        pa = _foot_track(seg_idx, w, segs, ends_of, moc_pts[:, a], {n: p[a] for n, p in key_pts.items()},
                         key_index)
        ankle_t[s] = _follow_steps(pa, moc_pts[:, a], key_pts["sus"][a], steps[s], w_ret, k_sus)
    # Root at the support foot: translate the body so its support ankle follows its blended path (the
    # body's path, not a stepping foot's); while the mocap has that foot in the air after the impact the
    # root passes (eased) to the other foot.
    alpha = stance[support] + (1.0 - stance[support]) * (1.0 - stance[other])
    root_shift = np.zeros((k, 3))
    for s, a_w in ((support, alpha), (other, 1.0 - alpha)):
        a_pt = rig.role_point(f"ankle_{s}")
        root_shift += a_w[:, None] * (paths[:, a_pt] - bpts[:, a_pt])
    wrist_t = {}
    for s in SIDES:
        p = rig.role_point(f"wrist_{s}")
        starts = np.stack([key_pts[n][p] for n in ends_of[:-1]])[seg_idx]
        ends = np.stack([key_pts[n][p] for n in ends_of[1:]])[seg_idx]
        wrist_t[s] = np.where(after[:, None], moc_pts[:, p], starts + w[:, None] * (ends - starts))

    # ---- 3. The limbs' swivels: the blended limb's, turned onto the new root-end axis (chain_pole),
    # falling back on the keys' mid-joint directions (slerped) where the blended limb is straight.
    chains = {"arm": ("shoulder", "elbow", "wrist"), "leg": ("hip", "knee", "ankle")}
    targets = {"arm": wrist_t, "leg": ankle_t}
    # Legs never snap straight: near full stretch the body is let down a little, except on and near
    # (within EDGE_S) the keys whose legs are the mocap's own (recognition, startle, return).
    mocap_keys = [frames[0], frames[-1]] + ([startle_frame] if i_s is not None else [])
    away = np.min(np.abs(frames[:, None] - np.array(mocap_keys)[None]), axis=1)
    soft = ease(away / (EDGE_S * fps))
    hips = {s: bpts[:, rig.role_point(f"hip_{s}")] for s in SIDES}
    leg_len = {s: sum(rig.leg_lengths[s]) for s in SIDES}

    def offset(shift_xy: np.ndarray) -> np.ndarray:
        off = root_shift.copy()
        off[:, :2] += shift_xy
        drop = np.zeros(k)
        for s in SIDES:
            drop = np.maximum(drop, _soft_reach_drop(hips[s] + off, ankle_t[s], leg_len[s]))
        off[:, 2] -= drop * soft
        return off

    off0 = offset(np.zeros((k, 2)))
    poles: dict[str, dict[str, np.ndarray]] = {c: {} for c in chains}
    for c, joints in chains.items():
        for s in SIDES:
            ids = [rig.role_point(f"{j}_{s}") for j in joints]
            root, mid, end = (bpts[:, i] for i in ids)
            back = _key_mid_dirs(key_pts, ids, ends_of, seg_idx, w)
            back[after] = _mid_dirs(*(moc_pts[after, i] for i in ids))
            length = (rig.arm_lengths if c == "arm" else rig.leg_lengths)[s][0]
            poles[c][s] = chain_pole(root, mid, end, root + off0, targets[c][s], back, length)
            if c == "arm":
                # Where the hand passes close to the shoulder the shoulder-wrist axis whips round: the
                # elbow leans toward the normal of the sweep, where it can stay while the axis turns.
                sweep = _sweep_swivel(root + off0, wrist_t[s], seg_idx, w, sum(rig.arm_lengths[s]))
                poles[c][s] = _lean_elbow(poles[c][s], unit(wrist_t[s] - (root + off0)), sweep)
    no_swivel = {s: np.zeros(k) for s in SIDES}

    def evaluate(shift_xy: np.ndarray, points_only: bool = False):
        # ``points_only``: no bone's rotation delta kept (track nothing), for a state only measured.
        return rig.evaluate(k, pelvis_offset=offset(shift_xy), wrist_targets=wrist_t, swivels=no_swivel,
                            arm_poles=poles["arm"], fix_feet=True, ankle_targets=ankle_t, outward=False,
                            leg_poles=poles["leg"], track=np.zeros(0, int) if points_only else None)

    # ---- 4. COM_des: the keys' COMs blended as the poses are, inside the support polygon until the
    # mocap first steps after the impact (from there the feet step as the mocap's do, and the COM moves
    # over them as the blend moves it).  The polygon changes at once where a heel or a toe leaves the
    # floor: the correction is spread over the neighbouring frames (the largest one near, then
    # smoothed), so the body does not jerk there; none on the key poses, faded in and out at the ends.
    state = evaluate(np.zeros((k, 2)), points_only=True)
    des = np.einsum("n,knj->kj", weights, paths)
    max_h = CONTACT_HEIGHT_M / mpu
    polys = _polygons({s: state.points[:, fidx[s]] for s in SIDES}, ground, max_h)
    clamp_until = min([st.a0 + 1 for st in steps.values() if st is not None], default=k)
    margin = polygon_margins(des[:, :2], polys)
    corr = np.zeros((k, 2))
    for f in np.flatnonzero(~(margin >= SYNTH_MARGIN_M / mpu)):
        if len(polys[f]) >= 3 and f < clamp_until:
            corr[f] = clamp_into_polygon(des[f, :2], polys[f], SYNTH_MARGIN_M / mpu) - des[f, :2]
    corr = _spread(corr, max(1, int(round(SPREAD_S * fps))))
    keyed = (kinds == "hold") | (np.arange(k) == k_sus)
    if i_s is not None:
        keyed[key_index["st"]] = True
    corr[keyed] = 0.0
    fade = ease(np.minimum(frames - frames[0], frames[-1] - frames) / (EDGE_S * fps))
    des[:, :2] += fade[:, None] * corr

    # ---- 5. Balance: the pelvis's horizontal shift, every frame at once (err_bal only).  The COM moves
    # with the shift by about the fraction of the mass the shift carries (all but the feet; the knees
    # about half): Newton steps on that Jacobian, each frame's slope then corrected from the COM's
    # actual response to the last step (a secant), converge in two or three evaluations.
    carried = np.ones(len(weights))
    for s in SIDES:
        carried[rig.foot_mask[s]] = 0.0
        carried[rig.role_point(f"knee_{s}")] = 0.5
    frac = float(weights @ carried)
    slope = np.full(k, frac)
    shift = np.zeros((k, 2))
    r = np.einsum("n,knj->kj", weights, state.points)[:, :2] - des[:, :2]
    iterations = 0
    while np.max(np.abs(r)) * mpu >= BALANCE_TOL_M and iterations < BALANCE_ITERATIONS:
        step = -r / slope[:, None]
        shift += step
        state = evaluate(shift)
        r_new = np.einsum("n,knj->kj", weights, state.points)[:, :2] - des[:, :2]
        ss = np.sum(step * step, axis=1)
        moved = ss > (1e-7 / mpu) ** 2
        secant = np.sum((r_new - r) * step, axis=1) / np.where(moved, ss, 1.0)
        slope = np.where(moved, np.clip(secant, 0.3 * frac, 1.5 * frac), slope)
        r = r_new
        iterations += 1
    if iterations == 0:
        state = evaluate(shift)      # the first state was evaluated for its points only
    for s in SIDES:
        _even_forearm_twist(rig, state, s, seg_idx, w)
    # A foot the mocap lifts for good (no landing before the return) hangs from its leg as the blend has
    # it while the mocap has it in the air: it turns with the re-solved shin.
    hung = np.zeros(k, bool)
    for s in SIDES:
        if steps[s] is None:
            _hang_foot(rig, state, s, 1.0 - stance[s])
            hung |= stance[s] < 1.0
    com = np.einsum("n,knj->kj", weights, state.points)
    pose = rig.to_channels(state, blended, i=None)
    feet_pts = {s: state.points[:, fidx[s]] for s in SIDES}
    if hung.any():
        redo = _polygons({s: p[hung] for s, p in feet_pts.items()}, ground, max_h)
        for f, poly in zip(np.flatnonzero(hung), redo, strict=True):
            polys[f] = poly
    margins = polygon_margins(com[:, :2], polys) * mpu
    return Synthesis(frames=frames, pose=pose, timing=t, support_side=support, key_frames=key_frames,
                     com=com, com_des=des, margin_m=margins, feet=feet_pts,
                     stats={"balance_shift_max_m": float(np.abs(shift).max() * mpu),
                            "balance_iterations": float(iterations)})


def _polygons(feet: dict[str, np.ndarray], ground: float, max_height: float) -> list[np.ndarray]:
    """Each frame's support polygon (N, 2) of the foot points (side -> (F, K, 3)) low enough (Section IV)."""
    low = {s: (p[..., 2].min(axis=1) - ground) < max_height for s, p in feet.items()}
    n = len(next(iter(feet.values())))
    return [support_polygon(feet, low, f, ground=ground, max_height=max_height) for f in range(n)]


def _mid_dirs(root: np.ndarray, mid: np.ndarray, end: np.ndarray) -> np.ndarray:
    """(K, 3) unit directions of mid joints (K, 3) off their root-end axes."""
    axis = unit(end - root)
    rel = mid - root
    return unit(rel - np.sum(rel * axis, axis=1, keepdims=True) * axis)


def _key_mid_dirs(key_pts: dict[str, np.ndarray], ids: list[int], ends_of: list[str], seg_idx: np.ndarray,
                  w: np.ndarray) -> np.ndarray:
    """(W, 3) the keys' mid-joint directions of a chain (point indices ``ids``), slerped along the blend."""
    dirs = {n: _mid_dirs(*(p[None, i] for i in ids))[0] for n, p in key_pts.items()}
    st = np.stack([dirs[n] for n in ends_of[:-1]])
    en = np.stack([dirs[n] for n in ends_of[1:]])
    return _slerp_dirs(st[seg_idx], en[seg_idx], w)


def _local(frames: np.ndarray, clip_index: int, frames_all: np.ndarray) -> int:
    """Index into the window ``frames`` of the clip frame ``clip_index`` (clamped to the window)."""
    return int(np.clip(np.argmin(np.abs(frames - frames_all[clip_index])), 0, len(frames) - 1))


def _frame_points(rig: PointRig, model: RigModel, world: np.ndarray) -> np.ndarray:
    """(F, N, 3) the points of ``rig`` (joints, attached and foot points) on poses ``world`` (F, B, 4, 4)."""
    out = np.empty((len(world), len(rig.names), 3))
    for name, i in rig.index.items():
        if name.startswith("head:"):
            out[:, i] = world[:, rig.skel.index(name[5:]), :3, 3]
    for name, p in model.attached_points(world).items():
        out[:, rig.index[name]] = p
    for s, geo in model.feet.items():
        fp = geo.world(world)
        for j, n in enumerate(geo.names):
            out[:, rig.index[f"foot_{s}:{n}"]] = fp[:, j]
    return out
