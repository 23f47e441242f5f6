"""Motion synthesis: from the mocap to the startle, to the sustained pose, and back (Section V-A).

The anticipation is a displacement map over the moving mocap whose keys are the startle and sustained
poses (Fig. 6), blended with ease-in / ease-out weights:

* recognition -> startle -> sustained: each bone's rotation is the mocap's times a displacement slerped
  from the identity to the startle's displacement to the sustained pose's, so the blend passes the
  startle with the mocap's own velocity.  The sustained pose is then held, so on the way to it the
  mocap's clock slows to a stop (:func:`_time_warp`): the blend comes to rest on the key instead of
  stopping dead there (where the limbs would snap round);
* sustained -> hold end: the sustained pose is held (no collision: about 1/3 s);
* hold end -> return: slerp from the sustained pose back to the moving mocap, equal to it at the return,
  over :data:`.timing.RETURN_S`, or (``budget_return``) as long as the displacement needs
  (:func:`.timing.return_seconds`, in ``Synthesis.timing``).

Then, on every frame of the window:

* the support foot (the planted foot nearest the ground-projected COM at recognition) is the root of
  the chain: the body is translated so that its support ankle follows its blended path (while the
  mocap has that foot in the air after the impact, the root passes to the other foot);
* the feet follow the mocap's feet in real time, displaced toward the keys (their contacts keep the
  mocap's timing), both locked as IK targets.  After the impact a foot planted in the held pose stays
  where it is until the mocap lifts that foot; then it takes on the mocap foot's motion, swings with
  it and lands where the mocap's foot lands (:func:`_follow_steps`), so neither foot slides when the
  mocap steps during the hold.
  A foot the mocap lifts for good before the return is taken there by the return's blend;
* each hand moves on a straight point-to-point path between its positions at the ends of each blend
  segment toward the keys (arm IK chains, Section V-A-1), bent round the shoulder where the line passes
  close to it (:func:`_around_shoulder`); in the hold and the return the hand is the blended arm's, and
  so it is in a segment whose line would whip the arm round (:func:`_lines_that_whip`: the line's
  shoulder-wrist axis turning faster than :data:`LINE_AXIS_DEG_S` and than the blended arm's).
  The elbow's swivel is the blended (displacement-mapped)
  arm's own, turned onto the path's shoulder-wrist axis (:func:`chain_pole`), so it is
  interpolated between the keys' and meets each key exactly; where the path passes close to the
  shoulder the hand is paced along its line by the arm's turn
  rather than evenly in distance (:func:`_hand_pace`: evenly, the shoulder-wrist axis whips round at
  the hand's speed over its distance from the shoulder as it goes by) and the forearm's twist about its
  own axis is evened out over the segment (:func:`_even_forearm_twist`).  The knees follow the blended
  legs' swivel likewise, and a leg near full stretch is eased (:func:`_soft_reach_drop`);
* balance (Section V-A-2): ``COM_des`` is the keys' COMs blended as the poses are, kept inside the
  support polygon of the frame (or no further outside it than the mocap's own COM) until the mocap first
  steps, and the pelvis is moved horizontally to put the COM there (``err_bal`` only; eased out on the
  keys, at the recognition and in the return, :func:`_key_fade`), the legs being IK chains to the
  feet; all frames at once, by Newton steps on the mass fraction the pelvis carries, refined per frame
  by secants.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import LinAlgError
from scipy.linalg.lapack import dgtsv

from .anticipation import PELVIS_EXTRA_M_S, AnticipationPoses, foot_point_indices, point_rig
from .body import com_weights
from .contact import HEIGHT_TOL_M, clamp_into_polygon, padded_margins, support_polygons
from .fk import world_matrices
from .pose import SIDES, PointRig, PoseState
from .rig import RigModel
from .rotations import (
    matrices_to_quaternions,
    normalise_quaternions,
    quaternion_multiply,
    quaternions_to_matrices,
)
from .skeleton import PoseChannels
from .threads import single_blas_thread
from .timing import Timing, ease, return_seconds, startle_key, with_return
from .vec import affine_inverse, cross3, nearest_rotations, unit

#: Balance keeps COM_des this far (m) inside the frame's support polygon (the key poses, already
#: balanced with a larger margin, are left as they are).
SYNTH_MARGIN_M: float = 0.005
#: The balance correction fades in over this long after recognition and out before the return (s).
EDGE_S: float = 0.1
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
#: A foot in the air at the impact swings to its landing in sped-up mocap time (:func:`_swing_time`)
#: after a step whose ankle rises at most this much (m) above its landing (not after a kick).
STEP_RISE_M: float = 0.25
#: A straight hand path (Section V-A-1) whose shoulder-wrist axis would turn faster than this (deg/s, and
#: faster than the blended arm's) gives way to the blended arm in that blend segment: a quarter of the
#: quality bound's 1,000 deg/s, the rest left to the elbow and the forearm, which turn faster than the
#: axis (on the sweep, 250 left 53 bakes over the bone-speed bound and 500 left 71).
LINE_AXIS_DEG_S: float = 250.0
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
    """Spherical interpolation of unit quaternions (..., 4) with weights broadcast over (...).

    ``q0``, ``q1`` and ``w`` broadcast against each other (a single quaternion, or one per bone, is
    measured once, not once per frame).  The quaternions are unit (to rounding: every one this module
    interpolates is a product of unit quaternions); the result is normalised."""
    q0 = np.asarray(q0, float)
    q1 = np.asarray(q1, float)
    dot = np.einsum("...i,...i->...", q0, q1)
    w = np.asarray(w, float)
    theta = np.arccos(np.minimum(np.abs(dot), 1.0))
    s = np.sin(theta)
    small = s < 1e-6
    if small.any():
        a = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(small, 1.0, s))
        b = np.where(small, w, np.sin(w * theta) / np.where(small, 1.0, s))
    else:
        a = np.sin((1.0 - w) * theta) / s
        b = np.sin(w * theta) / s
    b = np.where(dot < 0, -b, b)    # the shorter way round: q1 negated
    return _unit_quaternions(a[..., None] * q0 + b[..., None] * q1)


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
               target: np.ndarray, fallback: np.ndarray, upper: float | np.ndarray) -> np.ndarray:
    """(K, 3) pole of a two-bone chain re-solved from ``root`` to ``target`` (Section V-A-1).

    The blended chain's mid joint (``mid_b``) off its root-end axis, turned by the shortest arc from
    that axis onto the new root-target axis: the IK keeps the blended chain's swivel, so the elbow (the
    knee) turns with the displacement map and, on a key frame (where the blended chain is the key's and
    the target is the key's own), meets the key exactly.  A (nearly) straight blended chain has no
    swivel: ``fallback`` (unit directions) weighted by :data:`STRAIGHT_FRACTION` of the upper bone
    ``upper`` (a length, or (K, 1) one per row) takes over there.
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
    blended_hands: tuple[str, ...] = ()  # sides whose hand takes the blended arm's way, not lines (V-A-1)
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


def _bracket(at: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frames either side (window indices ``i0``, ``i1``) of fractional window indices ``at`` in a
    window of ``n`` frames, and the fractions ``f`` between them."""
    i0 = np.clip(np.floor(at).astype(int), 0, n - 1)
    return i0, np.minimum(i0 + 1, n - 1), at - i0


def _sample(values: np.ndarray, at: np.ndarray | tuple, rotations: bool = False) -> np.ndarray:
    """``values`` (W, ...) of the window's frames at fractional window indices ``at`` (W,) (or their
    :func:`_bracket`): linear between frames, or slerped for unit quaternions."""
    i0, i1, f = at if isinstance(at, tuple) else _bracket(at, len(values))
    if rotations:
        return slerp(values[i0], values[i1], np.broadcast_to(f.reshape((-1,) + (1,) * (values.ndim - 2)),
                                                             values[i0].shape[:-1]))
    return values[i0] + f.reshape((-1,) + (1,) * (values.ndim - 1)) * (values[i1] - values[i0])


def _on_clock(values: np.ndarray, clock: np.ndarray, rotations: bool = False) -> np.ndarray:
    """``values`` (W, C, ...) with each column read on its own ``clock`` (W, C): the window index
    (fractional) of the frame it shows on each frame (:func:`_sample`); a column on real time is
    left as it is."""
    out = values
    real = np.arange(len(values), dtype=float)[:, None]
    for c in np.flatnonzero((clock != real).any(axis=0)):
        if out is values:
            out = values.copy()
        out[:, c] = _sample(values[:, c], clock[:, c], rotations)
    return out


def _warped_blend(warped: np.ndarray, now: np.ndarray, disp: dict[str, np.ndarray], held: np.ndarray,
                  seg_idx: np.ndarray, w: np.ndarray, segs: list[Segment], ends_of: list[str],
                  rotations: bool = False) -> np.ndarray:
    """Every frame's value (W, ...) of the displacement map (Section V-A, Fig. 6).

    Toward the keys: the mocap in warped time (``warped``, :func:`_time_warp`, on those frames only, in
    order) displaced by the keys' displacements ``disp`` (key -> its displacement from the mocap at the
    time its frame shows; none for the mocap keys) interpolated with the eased weights ``w``; the hold:
    ``held`` (one value, or one per frame); the return: from ``held`` to the mocap ``now``.  Points are
    added and interpolated linearly, unit quaternions (``rotations``) multiplied on the right and slerped.
    The segments toward the keys are blended in one batch, each frame between its own segment's two
    displacements.
    """
    out = np.empty_like(now)
    ident = np.zeros(now.shape[1:])
    if rotations:
        ident[..., 0] = 1.0
    per_frame = np.ndim(held) == now.ndim
    tail = (1,) * (now.ndim - (2 if rotations else 1))
    toward = [i for i, sg in enumerate(segs) if sg.kind not in ("hold", "return")]
    m = np.isin(seg_idx, toward)
    if m.any():
        present = [i for i in toward if np.any(seg_idx == i)]
        if len(present) == 1:       # one pair of keys for every frame (broadcast)
            da, db = disp.get(ends_of[present[0]], ident), disp.get(ends_of[present[0] + 1], ident)
        else:                       # each frame's own segment's pair
            at = np.searchsorted(toward, seg_idx[m])
            da = np.stack([disp.get(ends_of[i], ident) for i in toward])[at]
            db = np.stack([disp.get(ends_of[i + 1], ident) for i in toward])[at]
        wm = w[m].reshape((-1,) + tail)
        if rotations:
            out[m] = quaternion_multiply(warped, slerp(da, db, np.broadcast_to(wm, warped.shape[:-1])))
        else:
            out[m] = warped + da + wm * (db - da)
    for i, sg in enumerate(segs):
        if sg.kind not in ("hold", "return"):
            continue
        m = seg_idx == i
        if not m.any():
            continue
        h = held[m] if per_frame else held        # (slerp broadcasts a single value)
        if sg.kind == "hold":
            out[m] = h
        else:
            # The held pose rides the mocap as the return takes it back: toward the mocap carrying the
            # hold's end displacement from it, by the same weight (Section V-B), so the displacement
            # falls as the weight rises instead of growing where the mocap moves on.
            i0 = int(np.flatnonzero(m)[0])
            ref = now[max(i0 - 1, 0)]
            h0 = h[0] if per_frame else h
            wm = w[m].reshape((-1,) + tail)
            if rotations:
                wb = np.broadcast_to(wm, now[m].shape[:-1])
                ride = quaternion_multiply(now[m], quaternion_multiply(quat_conj(ref), h0))
                out[m] = slerp(slerp(h, ride, wb), now[m], wb)
            else:
                ride = now[m] + (h0 - ref)
                mid = h + wm * (ride - h)
                out[m] = mid + wm * (now[m] - mid)
    return out


def _foot_track(seg_idx: np.ndarray, w: np.ndarray, segs: list[Segment], ends_of: list[str],
                moc: np.ndarray, keys: dict[str, np.ndarray], key_index: dict[str, int],
                rotations: bool = False, swing: np.ndarray | None = None) -> np.ndarray:
    """A foot's blend (W, ...) from the track of each segment's first key to its last's (Section V-A).

    The feet follow the mocap in real time, so that their contacts keep the mocap's timing: each key
    is a track (:data:`KEY_KIND`), except that the sustained key ends the approach as a displacement
    of the mocap (and is held from there).  ``moc`` (W, C, ...) is the mocap foot's value on every
    frame of the window (points, or unit quaternions with ``rotations``: slerped, and displaced by
    right multiplication), ``keys`` each key's value and ``key_index`` the window index of each key's
    frame.  ``swing`` (W, C): the window index (fractional) of the mocap frame each column's sustained
    track shows on each frame (:func:`_swing_time`: a free foot put down where the mocap lands it
    swings there with the mocap's own lift, sped up, instead of gliding along a displacement).
    """
    tracks: dict[tuple[str, str], np.ndarray] = {}

    def sped(name: str) -> np.ndarray:                  # (W, C, ...) the mocap on each column's swing time
        return moc if swing is None or name != "sus" else _on_clock(moc, swing, rotations)

    def track(name: str, kind: str) -> np.ndarray:      # (W, ...) a key's track on every frame
        if kind == MOCAP:
            return moc
        if (name, kind) not in tracks:
            if kind == DISPLACED:
                m = sped(name)
                at = m[key_index[name]]
                tracks[name, kind] = (quaternion_multiply(m, quaternion_multiply(quat_conj(at), keys[name]))
                                      if rotations else m + (keys[name] - at))
            else:
                tracks[name, kind] = np.broadcast_to(keys[name], moc.shape)
        return tracks[name, kind]

    # Each frame's two tracks (its segment's first and last key's), then one blend for all frames.
    which: list[tuple[str, str]] = []           # the distinct tracks, and each segment's two of them
    pair = np.zeros((len(segs), 2), int)
    for i, sg in enumerate(segs):
        approach = sg.kind in ("to_startle", "to_sustained")
        for j, n in enumerate((ends_of[i], ends_of[i + 1])):
            t = (n, DISPLACED if approach and n == "sus" else KEY_KIND[n])
            if t not in which:
                which.append(t)
            pair[i, j] = which.index(t)
    stacked = np.stack([track(*t) for t in which])                 # (T, W, ...)
    rows = np.arange(len(moc))
    a, b = stacked[pair[seg_idx, 0], rows], stacked[pair[seg_idx, 1], rows]
    if rotations:
        return slerp(a, b, np.broadcast_to(w.reshape((-1,) + (1,) * (moc.ndim - 2)), a.shape[:-1]))
    return a + w.reshape((-1,) + (1,) * (moc.ndim - 1)) * (b - a)


def _swing_sources(win: _Window, poses: AnticipationPoses, model: RigModel,
                   win_world: np.ndarray) -> dict[str, int]:
    """Side -> the window index of the mocap frame a foot in the air at the impact was put down from
    (Section III-B: :attr:`.anticipation.AnticipationPoses.feet_from`), where the mocap has it planted
    (a landing; not a foot put down at its look-ahead while the mocap's is still high), after a step:
    its ankle no higher on the way there (from the sustained key) than :data:`STEP_RISE_M` above its
    landing (not a kick, whose replay would raise the foot where the mocap still stands on it)."""
    out = {}
    sus = win.key_index["sus"]
    for s, j in poses.feet_from.items():
        i = int(j) - win.first
        if poses.planted_at_impact.get(s, True) or not (sus < i < win.k) or not win.flags[s][i]:
            continue
        z = win_world[sus:i + 1, model.skeleton.index(model.role_map[f"ankle_{s}"][0]), 2, 3]
        if (z.max() - z[-1]) * model.metres_per_unit <= STEP_RISE_M:
            out[s] = i
    return out


def _look_ahead_steps(win: _Window, poses: AnticipationPoses, model: RigModel, win_world: np.ndarray) -> None:
    """Give each foot put down at its look-ahead while the mocap's is still in the air (Section III-B:
    low there, or landing too far or too late) its step to the mocap's landing
    (:func:`_look_ahead_step`) in ``win.steps``, where its leg reaches along the way: from the held
    pose's hip, as the return takes it back to the mocap's, to the step's ankle, within
    :data:`SOFT_REACH` of the leg.  A longer step (a lunge the body has not followed) would stretch the
    knee straight and snap it; that foot stays and is taken to the mocap's by the return."""
    held = world_matrices(model.skeleton, poses.sustained.pose)[0]
    key = model.points(held[None])
    moc = model.points(win_world)
    legs = point_rig(model, held).leg_lengths
    for s, j in poses.feet_from.items():
        if s in poses.placed_ahead:      # its ground position is the look-ahead's, its sole the landing's
            j = poses.impact_index + poses.lookahead
        i = int(j) - win.first
        if poses.planted_at_impact.get(s, True) or not 0 <= i < win.k or win.flags[s][i]:
            continue
        step = _look_ahead_step(win.flags[s], win.impact, i)
        if step is None:
            continue
        span = slice(step.a0, step.b + 1)
        clock = _step_clock([step], win.k)[span, 0]
        ankle_m, off = moc[f"ankle_{s}"], key[f"ankle_{s}"][0] - moc[f"ankle_{s}"][step.src]
        ankle = _sample(ankle_m, clock) + (1.0 - step.e[span, None]) * off
        hip = key[f"hip_{s}"][0] + win.w_ret[span, None] * (moc[f"hip_{s}"][span] - key[f"hip_{s}"][0])
        if np.linalg.norm(ankle - hip, axis=1).max() <= SOFT_REACH[0] * sum(legs[s]):
            win.steps[s] = step


def _swing_time(win: _Window, source: dict[str, int], columns: list[str]) -> np.ndarray | None:
    """(W, C) for each foot column (its side in ``columns``) the window index of the mocap frame its
    sustained key's track shows: real time, except for a foot whose key pose comes from the mocap's
    landing after the impact (``source``: side -> its window index, :func:`_swing_sources`), whose time
    runs ahead from the recognition (eased in and out) so that it reaches the landing at the sustained
    key: the foot lifts, swings and lands as the mocap's does, in the time the threat leaves, instead of
    gliding to the landing along a displacement.  None when no foot's does."""
    k, sus = win.k, win.key_index["sus"]
    idx = np.arange(k, dtype=float)
    out = np.repeat(idx[:, None], len(columns), axis=1)
    ahead = False
    for c, side in enumerate(columns):
        j = source.get(side)
        if j is None or j <= sus or sus <= 0:
            continue
        out[:, c] = np.minimum(idx + ease(np.clip(idx / sus, 0.0, 1.0)) * (j - sus), k - 1)
        ahead = True
    return out if ahead else None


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
    src: int | None = None      # a foot put down at its look-ahead: the mocap frame its pose came from


def _step_of(planted: np.ndarray, impact: int) -> _Step | None:
    """The mocap's first step (lift-off after window index ``impact``, ``planted`` (W,) flags) if it
    lands before the window's last frame (Sections III-B, V-A).

    A foot the mocap has in the air at the impact was put down where the mocap lands it (Section III-B's
    origination, :func:`.anticipation.foot_sources`): it stays there until the mocap's foot lands, and
    its step is the mocap's next one from that landing (``imp`` is then the landing's index); None when
    the mocap's foot does not land before the window's last frame."""
    n = len(planted)
    if not planted[impact]:
        land = np.flatnonzero(planted[impact + 1:])
        if len(land) == 0 or impact + 1 + int(land[0]) >= n - 1:
            return None
        impact = impact + 1 + int(land[0])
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


def _look_ahead_step(planted: np.ndarray, impact: int, src: int) -> _Step | None:
    """The step of a foot the mocap has in the air at the impact (window index ``impact``) that was put
    down at its look-ahead, the mocap's frame ``src``, because the mocap lands it too far or too late
    for the key (Section III-B, :func:`.anticipation.foot_sources`): from the impact it lifts and goes
    on with the mocap's swing from ``src`` in time eased to reach the mocap's landing as the mocap does
    (:func:`_follow_steps`), instead of standing where it was put down until the mocap lands and then
    gliding there along the planted foot.  None when the mocap's foot lands after the window."""
    n = len(planted)
    if planted[impact] or not impact < src < n - 1:
        return None
    land = np.flatnonzero(planted[src:])
    if len(land) == 0 or src + int(land[0]) >= n - 1:
        return None
    b = src + int(land[0])
    idx = np.arange(n)
    return _Step(src, impact, b, np.zeros(n), ease((idx - impact) / max(b - impact, 1)), src=src)


def _step_clock(steps: list[_Step], n: int) -> np.ndarray:
    """(W, C) the window index of the mocap frame each column's step shows on each frame: real time,
    except for a look-ahead step (:func:`_look_ahead_step`), whose mocap runs from its source frame at
    the lift-off, from rest, to its landing at real-time pace (a cubic in time with those ends), so the
    foot lands as and when the mocap's does."""
    idx = np.arange(n, dtype=float)
    out = np.repeat(idx[:, None], len(steps), axis=1)
    for c, st in enumerate(steps):
        if st.src is None:
            continue
        span = max(st.b - st.a0, 1)
        d = min((st.src - st.a0) / span, 0.6)     # g(0) = d, g'(0) = 0, g(1) = g'(1) = 1: increasing
        u = np.clip((idx - st.a0) / span, 0.0, 1.0)
        g = d + (2.0 - 3.0 * d) * u ** 2 + (2.0 * d - 1.0) * u ** 3
        out[:, c] = np.where(idx <= st.b, st.a0 + span * g, idx)
    return out


def _follow_steps(path: np.ndarray, moc: np.ndarray, held: np.ndarray, steps: list[_Step | None],
                  w_ret: np.ndarray, hold_from: int, rotations: bool = False) -> np.ndarray:
    """The feet's tracks (W, T, 3) or (W, T, 4) that do not slide when the mocap steps after the impact
    (V-A): a track per column (a foot's point or bone), ``steps`` (T) its foot's step.

    From the sustained key (window index ``hold_from``) through the impact the foot stays ``held`` (T, ...)
    (its sustained position or orientation).  If the mocap then steps (its foot's step), the foot takes on
    the motion of the mocap's foot since the impact (its heel rising, eased in up to the lift-off),
    swings with it, its offset from it easing out over the mocap's flight, lands where the mocap's foot
    lands and follows it from there.  ``w_ret`` (W,) is the return's blend weight (0 in the hold): the
    result is blended to the mocap ``moc`` by it, as ``path`` (the plain blend, kept when the mocap does
    not step) is.
    """
    cols = [j for j, st in enumerate(steps) if st is not None]
    if not cols:
        return path
    imp = np.array([steps[j].imp for j in cols])      # each foot's reference: the impact, or its landing
    n = len(path)
    pre = np.arange(n)[:, None] <= np.array([steps[j].a0 for j in cols])      # (W, C)
    rho = np.stack([steps[j].rho for j in cols], axis=1)
    e = np.stack([steps[j].e for j in cols], axis=1)
    moc, held = moc[:, cols], held[cols]
    at_imp = moc[imp, np.arange(len(cols))]                              # (C, ...)
    moc_t = _on_clock(moc, _step_clock([steps[j] for j in cols], n), rotations)
    if rotations:
        moved = quaternion_multiply(moc, quat_conj(at_imp))             # the mocap foot's turn since imp
        ident = np.array([1.0, 0.0, 0.0, 0.0])                          # (slerp broadcasts)
        early = quaternion_multiply(slerp(ident, moved, rho), held)
        off = quaternion_multiply(quat_conj(at_imp), held)
        late = quaternion_multiply(moc_t, slerp(off, ident, e))
    else:
        early = held + rho[..., None] * (moc - at_imp)
        late = moc_t + (1.0 - e)[..., None] * (held - at_imp)
        # A look-ahead step's foot starts on the floor under the mocap's (higher) swinging foot: it never
        # dips below the line from its own height to the landing's.
        land = moc[np.array([steps[j].b for j in cols]), np.arange(len(cols))]
        line = held[..., 2] + e * (land[..., 2] - held[..., 2])
        ahead = np.array([steps[j].src is not None for j in cols])
        late[..., 2] = np.where(ahead, np.maximum(late[..., 2], line), late[..., 2])
    hold = np.where(pre[..., None], early, late)
    out = path.copy()
    h, mo, wr = hold[hold_from:], moc[hold_from:], w_ret[hold_from:, None]
    out[hold_from:, cols] = (slerp(h, mo, np.broadcast_to(wr, h.shape[:-1])) if rotations
                             else h + wr[..., None] * (mo - h))
    return out


def _pin_planted(track: np.ndarray, moc: np.ndarray, planted: np.ndarray, anchor: int, fade: np.ndarray,
                 rotations: bool = False) -> np.ndarray:
    """Feet's tracks (W, C, 3) points, or (W, C, 4) orientations with ``rotations``, that do not slide
    while the mocap's foot is planted, from the impact on (Section III-B: a planted foot stays planted;
    V-A): over each of the mocap's planted runs (``planted`` (W, C)) from the ``anchor`` frame (the
    impact's: the sustained key's pose is held exactly up to it) the track's offset from the mocap
    ``moc`` (horizontal; for orientations the turn by which the mocap's is right-multiplied) is held at
    its value where the run begins, times ``fade`` (W,) (1, falling to 0 over the return, which ends on
    the mocap).  The foot then moves with the mocap's planted foot (a heel strike rolling onto the sole,
    a creeping stance foot), where the plain blend holds it still.  Between runs (the mocap's foot in
    the air) the change of the offset is eased in over the flight (and faded likewise), so the foot
    lands with its next run's offset.  Before the anchor, and vertically, the track stands."""
    track = np.asarray(track, float)
    if rotations:
        d = quaternion_multiply(quat_conj(moc), track)
        ident = np.array([1.0, 0.0, 0.0, 0.0])
    else:
        d = track - moc
    out = d.copy()
    n = len(d)
    for c in range(d.shape[1]):
        mask = np.asarray(planted[:, c], bool).copy()
        mask[:anchor] = False
        edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
        runs = list(zip(edges[0::2], edges[1::2], strict=True))
        for a, b in runs:
            if rotations:
                out[a:b, c] = slerp(ident, d[a, c], np.broadcast_to(fade[a:b], (b - a,)))
            else:
                out[a:b, c, :2] = d[a, c, :2] * fade[a:b, None]
        # The flights between runs: the corrections at either end eased across.
        bounds = [anchor] + [x for r in runs for x in r] + [n]
        for p, q in zip(bounds[0::2], bounds[1::2], strict=True):
            if q <= p:
                continue
            sgl, f = ease((np.arange(p, q) - p + 1) / (q - p + 1)), fade[p:q]
            if rotations:
                before = quaternion_multiply(out[p - 1, c], quat_conj(d[p - 1, c])) if p > anchor else ident
                after = quaternion_multiply(out[q, c], quat_conj(d[q, c])) if q < n else ident
                corr = slerp(ident, slerp(before, after, sgl), f)
                out[p:q, c] = quaternion_multiply(corr, d[p:q, c])
            else:
                before = out[p - 1, c, :2] - d[p - 1, c, :2] if p > anchor else np.zeros(2)
                after = out[q, c, :2] - d[q, c, :2] if q < n else np.zeros(2)
                corr = (1.0 - sgl[:, None]) * before + sgl[:, None] * after
                out[p:q, c, :2] = d[p:q, c, :2] + f[:, None] * corr
    return quaternion_multiply(moc, out) if rotations else moc + out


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


def _segment_bounds(seg_idx: np.ndarray) -> np.ndarray:
    """(G, 2) the first and last window index of each blend segment present (:func:`_phase` gives them
    in time order, so each segment's frames are a run)."""
    step = np.diff(seg_idx)
    if np.any(step < 0):
        raise ValueError("blend segments out of order")
    cut = np.flatnonzero(step) + 1
    return np.stack([np.concatenate([[0], cut]), np.concatenate([cut - 1, [len(seg_idx) - 1]])], axis=1)


@dataclass
class _Passes:
    """How close the hands' straight paths pass their shoulders (:func:`_passes`), per blend segment (G:
    ``bounds`` (G, 2) first and last window index, ``seg`` (W,) each frame's) and side (S): the window
    index of the closest pass (``at`` (G, S)), how much it counts (``amount`` (G, S), 0-1, by
    :data:`PASS_NEAR`), whether it counts at all (``active``), and the unit normal of the plane of the
    path and the shoulder on that frame (``normal`` (G, S, 3))."""

    bounds: np.ndarray
    seg: np.ndarray
    at: np.ndarray
    amount: np.ndarray
    active: np.ndarray
    normal: np.ndarray


def _passes(root: np.ndarray, target: np.ndarray, seg_idx: np.ndarray, reach: np.ndarray,
            bounds: np.ndarray | None = None) -> _Passes:
    """Where the hands (``target`` (W, S, 3), on straight paths within each blend segment) pass their
    shoulders (``root`` (W, S, 3)) closest, and how close: the distance ``delta`` of the shoulder from
    the path on the frame the hand is nearest it, against :data:`PASS_NEAR` of the arm's length
    ``reach`` (S,).  Segments of fewer than three frames, or with a path of no length, never count.
    ``bounds``: :func:`_segment_bounds` of ``seg_idx``, where the caller has it."""
    bounds = _segment_bounds(seg_idx) if bounds is None else bounds
    first, last = bounds[:, 0], bounds[:, 1]
    line = target[last] - target[first]                             # (G, S, 3)
    line_n = np.linalg.norm(line, axis=-1)
    axis = target - root
    dist = np.linalg.norm(axis, axis=-1)                              # (W, S)
    span = np.arange(int((last - first).max()) + 1)
    rows = np.minimum(first[:, None] + span, last[:, None])            # (G, L) each segment's frames
    inside = (first[:, None] + span <= last[:, None])[..., None]
    at = first[:, None] + np.argmin(np.where(inside, dist[rows], np.inf), axis=1)          # (G, S)
    sides = np.arange(root.shape[1])
    nrm = cross3(axis[at, sides], line)
    nrm_n = np.linalg.norm(nrm, axis=-1)
    delta = nrm_n / np.where(line_n > 0, line_n, 1.0)
    amount = ease((PASS_NEAR[1] - delta / reach) / (PASS_NEAR[1] - PASS_NEAR[0]))
    active = ((last - first + 1 >= 3)[:, None] & ~(line_n < 1e-9 * reach) & (amount > 0.0))
    seg = np.searchsorted(first, np.arange(len(seg_idx)), "right") - 1     # each frame's segment (row)
    return _Passes(bounds, seg, at, amount, active, nrm / np.maximum(nrm_n, 1e-300)[..., None])


def _arm_bend(r: np.ndarray, l1: np.ndarray, l2: np.ndarray) -> np.ndarray:
    """How far an arm of bones ``l1``, ``l2`` (broadcast) bends to put its wrist ``r`` (...) from its
    shoulder: the elbow's angle plus the upper arm's angle off the shoulder-wrist axis, that one unfolded
    (it rises, then falls, with ``r``) so that the measure grows with ``r`` and its change is the angle
    both joints turn through (radians; ``r`` clamped to the arm's reach, as the IK clamps it)."""
    r = np.clip(r, np.abs(l1 - l2), l1 + l2)
    elbow = np.arccos(np.clip((l1 * l1 + l2 * l2 - r * r) / (2.0 * l1 * l2), -1.0, 1.0))
    up = np.arccos(np.clip((l1 * l1 + r * r - l2 * l2) / (2.0 * l1 * np.maximum(r, 1e-300)), -1.0, 1.0))
    top2 = l1 * l1 - l2 * l2             # the upper arm is furthest off the axis at r^2 = l1^2 - l2^2
    top = np.arccos(np.clip(np.sqrt(np.maximum(top2, 0.0)) / l1, -1.0, 1.0))
    return elbow + np.where(r * r <= top2, up, 2.0 * top - up)


def _interp_rows(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """Row-wise :func:`numpy.interp` of ``fp`` (R, L, C) at ``x`` (M,) (every row's) in ``xp`` (R, L)
    (non-decreasing, within [0, 1], as ``x``), held beyond each row's ends: (R, M, C)."""
    rows, n = xp.shape
    off = 2.0 * np.arange(rows)[:, None]            # the rows one after the other, 2 apart, with their
    xs = np.concatenate([off - 0.5, xp + off, off + 1.5], axis=1).ravel()       # ends held by sentinels
    fs = np.concatenate([fp[:, :1], fp, fp[:, -1:]], axis=1).reshape(rows * (n + 2), -1)
    at = (x + off).ravel()
    return np.stack([np.interp(at, xs, fs[:, c]) for c in range(fs.shape[1])], axis=-1).reshape(
        rows, len(x), -1)


#: The hands' pace along their lines (:func:`_hand_pace`): samples of a segment's weight, samples of the
#: arm's bend over its reach, and damped Gauss-Newton steps.
PACE_SAMPLES: int = 65
PACE_BEND_SAMPLES: int = 257
PACE_STEPS: int = 3
_PACE_GRID = np.linspace(0.0, 1.0, PACE_SAMPLES)
_BEND_GRID = np.linspace(0.0, 1.0, PACE_BEND_SAMPLES)


def _hand_pace(root: np.ndarray, start: np.ndarray, end: np.ndarray, seg_idx: np.ndarray, w: np.ndarray,
               bones: np.ndarray, bounds: np.ndarray | None = None) -> np.ndarray:
    """(W, S) how far along its straight line each hand is on each frame (Section V-A-1): 0 on ``start``,
    1 on ``end`` ((W, S, 3), each frame's segment's key positions).

    The paper prescribes the hands' paths, straight from key to key, not their pace.  Evenly in distance
    (the segment's eased weight ``w``), a line passing the shoulder (``root`` (W, S, 3)) at a distance
    ``delta`` turns the shoulder-wrist axis at ``v / delta`` as the hand goes by, and the upper arm, held
    on the cone about the axis that the elbow's bend allows there, turns with it: a hand passing a few
    centimetres from its shoulder whips the arm round far faster than the mocap ever turns it.  So where a
    line passes close (:func:`_passes`) the hand is paced by what the arm does instead: the pace that
    spreads the arm's motion evenly over the segment's weight, the minimum over paces ``u(w)`` (0 to 1,
    never back) of the energy ``sum |F(u_k, w_k) - F(u_k-1, w_k-1)|^2`` on :data:`PACE_SAMPLES` samples of
    ``w``, ``F`` the arm's state seen from the shoulder at that weight (the shoulder moves with the body):
    the axis's direction, the arm's bend (:func:`_arm_bend`, tabulated) and the distance along the line in
    arm lengths (travel costs a little too); :data:`PACE_STEPS` damped Gauss-Newton steps from the even
    pace (the normal equations are tridiagonal).  The hand keeps its line and its keys (0 and 1 at the
    segment's ends, with zero slope in time where ``w`` has it); the pace is blended with the even one by
    how close the line passes (``amount``, as :func:`_sweep_swivel` leans the elbow).  ``bones`` (S, 2):
    each arm's upper and lower bone lengths; ``bounds`` as :func:`_passes` has it.
    """
    reach = bones.sum(axis=1)
    d = end - start
    out = np.broadcast_to(w[:, None], d.shape[:2]).copy()
    ps = _passes(root, start + w[:, None, None] * d, seg_idx, reach, bounds)
    g, j = np.nonzero(ps.active)
    rows = len(g)
    if not rows:
        return out
    first, last = ps.bounds[g, 0], ps.bounds[g, 1]
    frames = np.minimum(first[:, None] + np.arange(int((last - first).max()) + 1), last[:, None])   # (R, L)
    wf = w[frames]
    grid, n, nb = _PACE_GRID, PACE_SAMPLES, PACE_BEND_SAMPLES
    rel0 = start[first, j][:, None] - _interp_rows(grid, wf, root[frames, j[:, None]])   # line - shoulder
    dd = d[first, j][:, None]                                          # (R, 1, 3)
    dd_n = np.broadcast_to(dd, (rows, n, 3))
    a2 = np.einsum("rnk,rnk->rn", dd, dd) / reach[j][:, None] ** 2     # (R, 1) the travel's weight, squared
    # The bend tabulated over 0..reach (piecewise linear: its slope is the table's, bounded where the
    # arm folds or stretches fully).
    scale = (nb - 1) / reach[j][:, None]
    sides, side_of = np.unique(j, return_inverse=True)           # (R, NB), the rows of one arm alike
    table = _arm_bend(_BEND_GRID * reach[sides][:, None], bones[sides, :1], bones[sides, 1:])[side_of]
    rr = np.arange(rows)[:, None]

    def state(u: np.ndarray, slopes: bool = True) -> tuple:
        """The arm's state on paces ``u`` (R, N): its steps from sample to sample (R, N-1, 4) (the
        axis's and the bend's) and the pace's (R, N-1), their energies (R,), and the state's slopes in
        ``u`` (R, N, 4; None without ``slopes``)."""
        p = rel0 + u[..., None] * dd
        r = np.sqrt(np.einsum("rnk,rnk->rn", p, p))
        inv = 1.0 / np.maximum(r, 1e-300)
        f = np.empty((rows, n, 4))
        jac = np.empty((rows, n, 4))
        f[..., :3] = p * inv[..., None]
        dr = np.einsum("rnk,rnk->rn", f[..., :3], dd_n)
        x = np.minimum(r * scale, nb - 1.0 - 1e-9)
        k = x.astype(int)
        h0, h1 = table[rr, k], table[rr, k + 1]
        f[..., 3] = h0 + (x - k) * (h1 - h0)
        if slopes:
            jac[..., :3] = (dd - f[..., :3] * dr[..., None]) * inv[..., None]
            jac[..., 3] = (h1 - h0) * scale * dr
        rf, ru = f[:, 1:] - f[:, :-1], u[:, 1:] - u[:, :-1]
        return (rf, ru, np.einsum("rnk,rnk->r", rf, rf) + a2[:, 0] * np.einsum("rn,rn->r", ru, ru),
                jac if slopes else None)

    m = n - 2                                       # the unknowns: each row's inner samples
    u = np.broadcast_to(grid, (rows, n)).copy()
    st = state(u)
    damp = np.full((rows, 1), 1e-3)
    band = np.zeros((3, rows, m))
    for it in range(PACE_STEPS):
        rf, ru, e, jac = st
        # The residuals are the steps; the gradient (halved) and the Gauss-Newton matrix of the inner
        # samples: diagonal 2 |J_k|^2, off-diagonal -J_k . J_k+1 (no coupling between rows).
        ji = jac[:, 1:-1]
        grad = np.einsum("rnk,rnk->rn", ji, rf[:, :-1] - rf[:, 1:]) + a2 * (ru[:, :-1] - ru[:, 1:])
        band[1] = 2.0 * (np.einsum("rnk,rnk->rn", ji, ji) + a2) * (1.0 + damp)
        off = -(np.einsum("rnk,rnk->rn", ji[:, :-1], ji[:, 1:]) + a2)
        band[0, :, 1:] = off
        band[2, :, :-1] = off
        step = _tridiagonal_solve(band.reshape(3, -1), -grad.ravel()).reshape(rows, m)
        trial = u.copy()
        trial[:, 1:-1] = np.clip(u[:, 1:-1] + step, 0.0, 1.0)
        trial = np.maximum.accumulate(trial, axis=1)                      # never back along the line
        last = it == PACE_STEPS - 1                 # (its state is not stepped from again: no slopes)
        st_t = state(trial, slopes=not last)
        better = st_t[2] < e
        if last:
            u = np.where(better[:, None], trial, u)
        elif better.all():
            u, st = trial, st_t
        elif better.any():
            u = np.where(better[:, None], trial, u)
            st = tuple(np.where(better.reshape((-1,) + (1,) * (was.ndim - 1)), now, was)
                       for was, now in zip(st, st_t, strict=True))
        damp = np.where(better[:, None], 0.3 * damp, 10.0 * damp)
    # The pace on each row's frames (the samples are even in w), blended by how close the line passes.
    x = wf * (n - 1)
    k = np.minimum(x.astype(int), n - 2)
    paced = u[rr, k] + (x - k) * (u[rr, k + 1] - u[rr, k])
    inner = (wf > 0.0) & (wf < 1.0)
    out[frames, j[:, None]] = np.where(inner, wf + ps.amount[g, j][:, None] * (paced - wf), wf)
    return out


def _tridiagonal_solve(band: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``scipy.linalg.solve_banded((1, 1), band, b)``: LAPACK's ``gtsv`` on the band's three diagonals
    (what that calls for one band either side), without its argument checks."""
    x, info = dgtsv(band[2, :-1], band[1], band[0, 1:], b)[3:]
    if info > 0:
        raise LinAlgError("singular matrix")
    return x


def _soft_reach_drop(d: np.ndarray, length: np.ndarray | float) -> np.ndarray:
    """(W, ...) how far to lower hips ``d`` (W, ..., 3) above their ankles for legs of ``length`` (...)
    (SOFT_REACH)."""
    dist = np.sqrt(np.sum(d * d, axis=-1))          # np.linalg.norm's arithmetic
    lo, hi = SOFT_REACH[0] * length, SOFT_REACH[1] * length
    band = 2.0 * (hi - lo)
    excess = np.maximum(dist - lo, 0.0)
    ease_out = np.where(excess <= band, excess ** 2 / (2.0 * band), excess - band / 2.0)
    want = dist - ease_out
    horiz2 = d[..., 0] ** 2 + d[..., 1] ** 2
    top = np.sqrt(np.maximum(want ** 2 - horiz2, 0.0))
    return np.where(excess > 0, np.maximum(d[..., 2] - top, 0.0), 0.0)


def _spread(corr: np.ndarray, radius: int) -> np.ndarray:
    """(W, 2) corrections with each component replaced by the largest (in size) within ``radius``
    frames, then smoothed by a moving average of the same radius: at least as large as the original
    near its peaks, and without steps."""
    n = len(corr)
    if n < 2:
        return corr
    # Each frame's window of 2 r + 1 frames, the ends repeated beyond the window's edges.
    win = np.clip(np.arange(n)[:, None] + np.arange(-radius, radius + 1), 0, n - 1)      # (W, 2r+1)
    vals = corr[win]                                                                   # (W, 2r+1, 2)
    pick = np.take_along_axis(vals, np.abs(vals).argmax(axis=1)[:, None], axis=1)[:, 0]
    pad = pick[np.clip(np.arange(-radius, n + radius), 0, n - 1)]
    kernel = np.ones(2 * radius + 1) / (2 * radius + 1)
    return np.stack([np.convolve(pad[:, j], kernel, mode="valid") for j in range(corr.shape[1])], axis=1)


def _even_forearm_twist(rig: PointRig, state, seg_idx: np.ndarray, w: np.ndarray,
                        bounds: np.ndarray | None = None) -> None:
    """Even out the twist of the re-solved forearms about their own axes in ``state`` (Section V-A-1).

    The arm's IK turns the upper arm and then the forearm onto their new directions by shortest arcs;
    that leaves the forearm's twist about its own axis (relative to the upper arm) to chance: where the
    arm's plane turns fast (a hand passing close to the shoulder) it twists fast one way and
    back.  Within each blend segment the forearm is turned about its axis so that its twist changes
    evenly with the segment's eased weight ``w`` (W,) instead: by the twist the IK gives it over the
    whole segment, spread like the blend.  Its direction, and everything on the keys (the segment
    ends), stay as they are; the hand turns with it.  Both arms at once.  ``bounds``: the segments'
    (:func:`_segment_bounds`), where the caller has them.
    """
    fores = [rig.arm[s][1] for s in SIDES if int(rig.skel.parents[rig.arm[s][1]]) in rig.slot]
    if not fores:
        return
    parents = [int(rig.skel.parents[f]) for f in fores]
    worlds = rig.worlds if len(rig.worlds) == len(state.points) else rig.worlds[[0]]
    both = parents + fores
    rot = nearest_rotations(state.deltas[:, [rig.slot[b] for b in both]] @ worlds[:, both, :3, :3])
    par, cur = rot[:, :len(fores)], rot[:, len(fores):]                  # (K, S, 3, 3)
    # The forearm's turn relative to the upper arm from each frame to the next, S = L_{t-1}^T L_t with
    # L = par^T cur; its twist about the bone's Y is 2 atan2(y, w) of its quaternion, and
    # (S02 - S20, 1 + trace S) = 4 w (y, w).
    local = _t(par) @ cur
    step = _t(local[:-1]) @ local[1:]
    twist = 2.0 * np.arctan2(step[..., 0, 2] - step[..., 2, 0],
                             1.0 + step[..., 0, 0] + step[..., 1, 1] + step[..., 2, 2])
    twist = np.concatenate([np.zeros((1, len(fores))), twist])
    twist = (twist + np.pi) % (2.0 * np.pi) - np.pi                       # about the bones' Y
    # Each segment's twist summed from its first frame ((G, L) runs of frames, padded with nothing).
    bounds = _segment_bounds(seg_idx) if bounds is None else bounds
    span = np.arange(int((bounds[:, 1] - bounds[:, 0]).max()) + 1)
    frames = bounds[:, :1] + span                                         # (G, L)
    inside = frames <= bounds[:, 1:]
    frames = np.minimum(frames, bounds[:, 1:])
    total = np.cumsum(np.where(inside[..., None], twist[frames], 0.0), axis=1)   # (G, L, S)
    net = (total[np.arange(len(bounds)), bounds[:, 1] - bounds[:, 0]] + np.pi) % (2.0 * np.pi) - np.pi
    turn = np.empty(twist.shape)
    g, j = np.nonzero(inside)
    turn[frames[g, j]] = w[frames[g, j], None] * net[g] - total[g, j]    # the least twist from key to key
    # The forearm turned about its own Y axis: par R(local) R_y(turn) = cur R_y(turn), so in world
    # cur R_y(turn) cur^T.
    c, sn = np.cos(turn), np.sin(turn)
    r_y = np.zeros(turn.shape + (3, 3))
    r_y[..., 0, 0] = r_y[..., 2, 2] = c
    r_y[..., 0, 2], r_y[..., 2, 0] = sn, -sn
    r_y[..., 1, 1] = 1.0
    fix = cur @ r_y @ _t(cur)
    for j, fore in enumerate(fores):
        if not np.any(np.abs(turn[:, j]) > 1e-9):
            continue
        state.deltas[:, rig.sub[fore]] = fix[:, j, None] @ state.deltas[:, rig.sub[fore]]
        elbow = state.points[:, rig.head_point(fore)][:, None]
        m = rig.moved[fore]
        state.points[:, m] = elbow + (state.points[:, m] - elbow) @ _t(fix[:, j])


def _t(m: np.ndarray) -> np.ndarray:
    """The transposes of (..., 3, 3) matrices, contiguous (a batched matmul of strided ones is slow)."""
    return np.ascontiguousarray(np.swapaxes(m, -1, -2))


def _hang_foot(rig: PointRig, state, side: str, amount: np.ndarray) -> None:
    """Turn the foot of ``side`` (and what it carries) in ``state`` by ``amount`` (K,) of its shin's
    turn, about the ankle: 0 keeps the foot's world orientation (a planted foot), 1 keeps its angle to
    the shin (a foot in the air)."""
    if not np.any(amount > 0):
        return
    _, shin, foot = rig.leg[side]
    d_shin = state.deltas[:, rig.slot[shin]]
    ident = np.array([1.0, 0.0, 0.0, 0.0])                              # (slerp broadcasts)
    turn = quaternions_to_matrices(slerp(ident, matrices_to_quaternions(d_shin), amount))
    sub = rig.sub[foot]
    state.deltas[:, sub] = turn[:, None] @ state.deltas[:, sub]
    mask = rig.foot_mask[side]
    ankle = state.points[:, rig.head_point(foot)][:, None]
    state.points[:, mask] = ankle + (state.points[:, mask] - ankle) @ _t(turn)


def _arm_rotations(obj_inv: np.ndarray, world: np.ndarray) -> np.ndarray:
    """(F, ..., 4) armature-space rotations (unit quaternions) of bone world matrices (F, ..., 4, 4)."""
    m = obj_inv[:3, :3] @ world[..., :3, :3]
    return matrices_to_quaternions(m / np.linalg.norm(m, axis=-2, keepdims=True))


def _orient_subtree(world: np.ndarray, skel, bones: list[int], rot: np.ndarray, obj: np.ndarray,
                    obj_inv: np.ndarray) -> None:
    """Turn bones ``bones`` (none carrying another) and everything each carries about its head so that
    the bones' armature-space orientations become ``rot`` (F, len(bones), 3, 3); ``world`` (F, B, 4, 4)
    is changed in place."""
    plain = np.array_equal(obj, np.eye(4))       # the usual armature: world = armature space
    arm = world[:, bones] if plain else obj_inv @ world[:, bones]
    cur = arm[..., :3, :3] / np.linalg.norm(arm[..., :3, :3], axis=-2, keepdims=True)
    g = rot @ _t(cur)
    head = arm[..., :3, 3]
    x = np.broadcast_to(np.eye(4), g.shape[:-2] + (4, 4)).copy()
    x[..., :3, :3] = g
    x[..., :3, 3] = head - np.einsum("fbij,fbj->fbi", g, head)
    if not plain:
        x = obj @ x @ obj_inv
    parents = np.asarray(skel.parents)
    for j, bone in enumerate(bones):
        sub = np.arange(len(parents)) == bone           # the bone and its descendants
        while True:
            more = sub | ((parents >= 0) & sub[parents])
            if np.array_equal(more, sub):
                break
            sub = more
        world[:, sub] = x[:, j, None] @ world[:, sub]


@dataclass
class _Window:
    """The window from recognition to return (Section V-A): its frames, the keys and blend segments on
    them, the mocap's warped time on the way to the keys, and the feet's steps after the impact."""

    frames: np.ndarray              # (W,) scene frames
    sel: slice | np.ndarray         # the window's frames in the clip
    first: int                      # clip index of the window's first frame
    key_frames: dict[str, int]      # 'startle' / 'sustained' -> the integer frame its pose is keyed on
    startle_frame: float | None     # the startle key's frame (None: no startle key)
    names: list[str]                # the posed keys: 'sus', then 'st' with a startle key
    segs: list[Segment]
    seg_idx: np.ndarray             # (W,) each frame's segment
    w: np.ndarray                   # (W,) its eased weight
    kinds: np.ndarray               # (W,) its segment's kind
    ends_of: list[str]              # the keys at the segments' ends
    key_index: dict[str, int]       # key -> window index of its frame
    w_ret: np.ndarray               # (W,) the return's weight (0 elsewhere)
    steps: dict[str, _Step | None]  # side -> the mocap foot's first step after the impact
    stance: dict[str, np.ndarray]   # side -> (W,) how much the foot roots the body
    at_keys: tuple                  # :func:`_bracket` of the warped time on the posed keys' frames
    at_toward: tuple                # ... and on the frames toward the keys
    impact: int = 0                 # window index of the impact frame
    flags: dict[str, np.ndarray] | None = None  # side -> (W,) the mocap's planted flags

    @property
    def k(self) -> int:
        return len(self.frames)


def _nearest(frames: np.ndarray, frame: float) -> int:
    return int(np.argmin(np.abs(frames - frame)))


def _window(frames_all: np.ndarray, t: Timing, has_startle: bool, planted: dict[str, np.ndarray],
            fps: float) -> _Window:
    """The window's frames, keys (on whole frames), blend segments and the feet's steps (Section V-A)."""
    lo, hi = t.window
    sel = np.flatnonzero((frames_all >= lo - 1e-6) & (frames_all <= hi + 1e-6))
    if len(sel) < 2:
        raise ValueError(f"the clip has no frames between recognition ({t.recognize:.1f}) and return "
                         f"({t.ret:.1f})")
    frames = frames_all[sel]
    k = len(frames)
    first = int(sel[0])
    if sel[-1] - first + 1 == len(sel):
        sel = slice(first, int(sel[-1]) + 1)           # the window's frames are a run: views, not copies
    i_p = _nearest(frames_all, round(t.sustain))
    key_frames = {"sustained": int(round(frames_all[i_p]))}
    startle_frame = None
    i_s = None
    if has_startle and t.startle is not None:
        i_s = _nearest(frames_all, startle_key(t.recognize, t.startle, t.fps))
        if frames_all[i_s] < frames_all[i_p]:
            startle_frame = float(frames_all[i_s])
            key_frames["startle"] = int(round(startle_frame))
        else:
            i_s = None
    segs = _segments(t, startle_frame)
    segs[-2].start = segs[-3].end = float(frames_all[i_p])  # the hold starts on the sustained key
    seg_idx, w = _phase(frames, segs)
    kinds = np.array([sg.kind for sg in segs])[seg_idx]
    ends_of = ["rec", "st", "sus", "sus", "ret"] if i_s is not None else ["rec", "sus", "sus", "ret"]
    key_index = {"rec": 0, "sus": _local(frames, i_p, frames_all), "ret": k - 1}
    if i_s is not None:
        key_index["st"] = _local(frames, i_s, frames_all)
    k_impact = int(np.clip(np.searchsorted(frames, t.impact - 1e-6), 0, k - 1))
    w_ret = np.where(kinds == "return", w, 0.0)
    flags = {s: np.asarray(planted[s][sel], bool) for s in SIDES}
    steps = {s: _step_of(flags[s], k_impact) for s in SIDES}
    stance = {s: _stance_weight(flags[s], k_impact, max(1, int(round(EDGE_S * fps)))) for s in SIDES}
    names = ["sus"] + (["st"] if i_s is not None else [])
    wi = np.interp(_time_warp(frames, segs), frames, np.arange(k))   # window index of the warped time
    at_keys = np.array([wi[key_index[n]] for n in names])            # ... on each key's frame
    toward = np.flatnonzero(np.isin(kinds, ("to_startle", "to_sustained")))  # where it shows warped time
    return _Window(frames, sel, first, key_frames, startle_frame, names, segs, seg_idx, w, kinds, ends_of,
                   key_index, w_ret, steps, stance, _bracket(at_keys, k), _bracket(wi[toward], k), k_impact,
                   flags)


@dataclass
class _Blend:
    """The displacement-mapped pose of the window (Section V-A, Fig. 6) and the keys' forward kinematics."""

    pose: PoseChannels              # (W) the blended channels
    world: np.ndarray               # (W, B, 4, 4) their world matrices, the ankles oriented as the feet's
    key_world: dict[str, np.ndarray]  # posed key -> (B, 4, 4)
    ankles: list[int]               # the ankle bones


def _blend_pose(model: RigModel, clip: PoseChannels, win: _Window, win_world: np.ndarray,
                poses: AnticipationPoses, swing: dict[str, int]) -> _Blend:
    """Rotations and locations: the mocap in warped time displaced toward the startle and sustained keys,
    held, and blended back (Section V-A); the feet's bones as the feet follow the mocap (V-A)."""
    skel = model.skeleton
    k, names, sel = win.k, win.names, win.sel
    q_clip = _unit_quaternions(clip.rotation[sel])     # (W, B, 4)
    l_clip = clip.location[sel]
    key_pose = {"sus": poses.sustained.pose, "st": poses.startle}
    key_rot = {n: key_pose[n].rotation[0] for n in names}
    key_loc = {n: key_pose[n].location[0] for n in names}
    q_keys = _sample(q_clip, win.at_keys, True)
    l_keys = _sample(l_clip, win.at_keys)
    disp_rot = {n: quaternion_multiply(quat_conj(q_keys[i]), key_rot[n]) for i, n in enumerate(names)}
    disp_loc = {n: key_loc[n] - l_keys[i] for i, n in enumerate(names)}
    # The warped time is only shown on the way to the keys (:func:`_warped_blend`).
    rot = _warped_blend(_sample(q_clip, win.at_toward, True), q_clip, disp_rot, key_rot["sus"], win.seg_idx,
                        win.w, win.segs, win.ends_of, True)
    loc = _warped_blend(_sample(l_clip, win.at_toward), l_clip, disp_loc, key_loc["sus"], win.seg_idx, win.w,
                        win.segs, win.ends_of)
    # The feet: the bones below the ankle by their local rotations, the ankle bone by its orientation
    # (which the legs' IK keeps), both feet's in one batch (the key poses' forward kinematics first, for
    # the ankles' keys); the orientations are set after the blended pose's forward kinematics.
    obj = skel.object_matrix
    obj_inv = affine_inverse(obj)
    key_world = dict(zip(names, world_matrices(skel, PoseChannels(*(
        np.concatenate([getattr(key_pose[n], a)[:1] for n in names])
        for a in ("frames", "location", "rotation", "scale")))), strict=True))
    toes = [skel.index(n) for s in SIDES for n in model.role_map.get(f"toe_{s}") or []]
    ankles = [skel.index(model.role_map[f"ankle_{s}"][0]) for s in SIDES]
    q_a = _arm_rotations(obj_inv, np.concatenate([win_world[:, ankles], np.stack([key_world[n][ankles]
                                                                                  for n in names])]))
    moc_f = np.concatenate([q_clip[:, toes], q_a[:k]], axis=1)            # (W, toes + ankles, 4)
    keys_f = {n: np.concatenate([key_rot[n][toes], q_a[k + i]]) for i, n in enumerate(names)}
    sides = [s for s in SIDES for _ in model.role_map.get(f"toe_{s}") or []] + list(SIDES)
    q_f = _foot_track(win.seg_idx, win.w, win.segs, win.ends_of, moc_f, keys_f, win.key_index, rotations=True,
                      swing=_swing_time(win, swing, sides))
    foot_steps = [win.steps[s] for s in SIDES for _ in model.role_map.get(f"toe_{s}") or []]
    q_f = _follow_steps(q_f, moc_f, keys_f["sus"], foot_steps + [win.steps[s] for s in SIDES], win.w_ret,
                        win.key_index["sus"], True)
    fade = np.where(win.frames > win.frames[-1] - 1e-9, 0.0, 1.0 - win.w_ret)
    q_f = _pin_planted(q_f, moc_f, np.stack([win.flags[s] for s in sides], axis=1), win.impact,
                       fade, rotations=True)
    rot[:, toes] = q_f[:, :len(toes)]
    blended = PoseChannels(win.frames.copy(), loc, _unit_quaternions(rot), np.array(clip.scale[sel]))
    bworld = world_matrices(skel, blended)
    _orient_subtree(bworld, skel, ankles, quaternions_to_matrices(q_f[:, len(toes):]), obj, obj_inv)
    return _Blend(blended, bworld, key_world, ankles)


class _LaidOutPoints:
    """The ``points`` of a :class:`.pose.PointRig` on every frame of ``world`` (attached points ride
    their bones on every frame), keeping the rig's :class:`_Layout` for the mocap's and keys' points."""

    def __init__(self, model: RigModel, world: np.ndarray) -> None:
        self.model, self.world = model, world
        self.layout: _Layout | None = None

    def __call__(self, rig: PointRig) -> np.ndarray:
        self.layout = _point_layout(rig, self.model)
        return _frame_points(self.layout, self.world)


@dataclass
class _Points:
    """The points of the blended pose (its :class:`.pose.PointRig`), of the mocap and of the keys."""

    rig: PointRig
    blended: np.ndarray             # (W, N, 3)
    mocap: np.ndarray               # (W, N, 3)
    keys: dict[str, np.ndarray]     # key -> (N, 3): 'rec', 'ret' (the mocap there) and the posed keys
    weights: np.ndarray             # (N,) COM weights (:func:`.body.com_weights`)
    feet: dict[str, np.ndarray]     # side -> the foot points' indices
    after: np.ndarray               # (W,) the frames after a fractional return: the mocap's


def _window_points(model: RigModel, world: np.ndarray, win: _Window, win_world: np.ndarray, blend: _Blend,
                   t: Timing) -> _Points:
    """The :class:`_Points` of the window; the mocap keys are the mocap at the (fractional) recognition
    and return times."""
    frames, k = win.frames, win.k
    bworld = blend.world
    points = _LaidOutPoints(model, bworld)
    rig = PointRig(model.skeleton, model.role_map, bworld, model.point_rig_attachments(bworld[0]),
                   points=points)
    layout = points.layout
    moc_pts = _frame_points(layout, win_world)
    # The frame before the window and the key poses' points in one batch.
    singles = _frame_points(layout, np.stack([world[max(win.first - 1, 0)]]
                                             + [blend.key_world[n] for n in win.names]))
    before = singles[0]
    f_rec = float(np.clip(t.recognize - frames[0] + 1.0, 0.0, 1.0))     # 1: on the window's first frame
    f_ret = float(np.interp(t.ret, frames, np.arange(k)))
    key_pts = {"rec": before + f_rec * (moc_pts[0] - before), "ret": _sample(moc_pts, np.array([f_ret]))[0]}
    key_pts.update({n: singles[1 + i] for i, n in enumerate(win.names)})
    return _Points(rig, rig.frame_positions, moc_pts, key_pts, com_weights(rig, model.total_mass, model.sex),
                   foot_point_indices(rig), frames > t.ret + 1e-9)


def _support_side(pts: _Points, planted: dict[str, np.ndarray], first: int) -> str:
    """The support foot (Section V-A): the planted foot nearest the ground-projected COM at recognition."""
    com_rec = pts.weights @ pts.keys["rec"]
    dist = {}
    for s in SIDES:
        a = pts.keys["rec"][pts.rig.role_point(f"ankle_{s}")]
        dist[s] = np.linalg.norm((a - com_rec)[:2]) - (1e3 if planted[s][first] else 0.0)
    return min(dist, key=dist.get)


@dataclass
class _Paths:
    """The blended paths the limbs and the root follow (Section V-A-1)."""

    com: np.ndarray                 # (W, N, 3) every point displaced as the pose is (for COM_des)
    ankles: dict[str, np.ndarray]   # side -> (W, 3) the ankle's target, as the feet follow the mocap
    root_shift: np.ndarray          # (W, 3) the body's translation rooting it at the support foot
    wrists: np.ndarray              # (W, S, 3) the wrists' targets on their straight lines
    bounds: np.ndarray              # (G, 2) each blend segment's first and last frame
    arm_blend: np.ndarray           # (W, S) frames whose wrist is the blended arm's, not a line's


def _paths(rig: PointRig, win: _Window, pts: _Points, support: str, fps: float,
           swing: dict[str, int]) -> _Paths:
    """Every point displaced from the mocap toward the keys as the pose is (the body's root and COM_des);
    the ankles as the feet are; straight lines between the keys for the wrists, each hand paced by the
    arm's turn where its line passes close to the shoulder (Section V-A-1), except where a line would
    whip the arm round (:func:`_lines_that_whip`)."""
    k, seg_idx, w, ends_of = win.k, win.seg_idx, win.w, win.ends_of
    moc_pts, key_pts, bpts = pts.mocap, pts.keys, pts.blended
    p_keys = _sample(moc_pts, win.at_keys)
    disp_pts = {n: key_pts[n] - p_keys[i] for i, n in enumerate(win.names)}
    paths = _warped_blend(_sample(moc_pts, win.at_toward), moc_pts, disp_pts, key_pts["sus"], seg_idx, w,
                          win.segs, ends_of)
    a_pts = [rig.role_point(f"ankle_{s}") for s in SIDES]
    moc_a = moc_pts[:, a_pts]
    pa = _foot_track(seg_idx, w, win.segs, ends_of, moc_a, {n: p[a_pts] for n, p in key_pts.items()},
                     win.key_index, swing=_swing_time(win, swing, list(SIDES)))
    pa = _follow_steps(pa, moc_a, key_pts["sus"][a_pts], [win.steps[s] for s in SIDES], win.w_ret,
                       win.key_index["sus"])
    fade = np.where(pts.after, 0.0, 1.0 - win.w_ret)
    pa = _pin_planted(pa, moc_a, np.stack([win.flags[s] for s in SIDES], axis=1), win.impact,
                      fade)
    # Root at the support foot: translate the body so its support ankle follows its blended path (the
    # body's path, not a stepping foot's); while the mocap has that foot in the air after the impact the
    # root passes (eased) to the other foot.
    other = "r" if support == "l" else "l"
    stance = win.stance
    alpha = stance[support] + (1.0 - stance[support]) * (1.0 - stance[other])
    root_shift = np.zeros((k, 3))
    for s, a_w in ((support, alpha), (other, 1.0 - alpha)):
        a_pt = rig.role_point(f"ankle_{s}")
        root_shift += a_w[:, None] * (paths[:, a_pt] - bpts[:, a_pt])
    w_pts = [rig.role_point(f"wrist_{s}") for s in SIDES]
    starts = np.stack([key_pts[n][w_pts] for n in ends_of[:-1]])[seg_idx]
    ends = np.stack([key_pts[n][w_pts] for n in ends_of[1:]])[seg_idx]
    # Each hand on its straight line, paced by the arm's turn where the line passes close to the shoulder.
    shoulders = bpts[:, [rig.role_point(f"shoulder_{s}") for s in SIDES]] + root_shift[:, None]
    bounds = _segment_bounds(seg_idx)          # (G, 2) each blend segment's first and last frame
    pace = _hand_pace(shoulders, starts, ends, seg_idx, w, np.array([rig.arm_lengths[s] for s in SIDES]),
                      bounds)
    arm = bpts[:, w_pts] - bpts[:, [rig.role_point(f"shoulder_{s}") for s in SIDES]]
    wrists = _around_shoulder(shoulders, starts, ends, starts + pace[..., None] * (ends - starts), arm, win,
                              reach=np.array([sum(rig.arm_lengths[s]) for s in SIDES]), bounds=bounds)
    # The hold and the return (V-B): the blended arm's own wrist (the held pose's, then its rotations
    # slerped back; the body rooted as the paths are), which falls back to the mocap steadily; a straight
    # line back can pass inside the arm's fold.
    own = bpts[:, w_pts] + root_shift[:, None]
    toward = [i for i, sg in enumerate(win.segs) if sg.kind in ("to_startle", "to_sustained")]
    back = np.isin(win.kinds, ("hold", "return"))[:, None] | _lines_that_whip(shoulders, wrists, own, bounds,
                                                                              win.seg_idx, toward, fps)
    wrists = np.where(back[..., None], own, wrists)
    wrists = np.where(pts.after[:, None, None], moc_pts[:, w_pts], wrists)
    return _Paths(paths, {s: pa[:, j] for j, s in enumerate(SIDES)}, root_shift, wrists, bounds,
                  back & ~pts.after[:, None])


def _lines_that_whip(shoulders: np.ndarray, lines: np.ndarray, own: np.ndarray, bounds: np.ndarray,
                     seg_idx: np.ndarray, toward: list[int], fps: float) -> np.ndarray:
    """(W, S) the frames of each blend segment and side whose straight hand path (Section V-A-1,
    ``lines`` (W, S, 3)) would turn the shoulder-wrist axis faster than :data:`LINE_AXIS_DEG_S` and
    than the blended arm's own wrist (``own``) turns it: there the hand takes the blended arm's way
    (its rotations slerped between the same keys, so it meets them at the segment's ends) instead,
    for every segment of the approach (``toward``: the segments' indices) if for one of them.
    A straight line between two keys can pass the shoulder on the far side of the blended arm's
    sweep, or have to cover a large turn in a few frames; its axis then whips round (issue 11's
    speed budget)."""
    def peak_turn(wr: np.ndarray) -> np.ndarray:         # (G, S) each segment's fastest axis turn, deg/s
        axis = unit(wr - shoulders)
        step = np.degrees(np.arccos(np.clip(np.sum(axis[1:] * axis[:-1], axis=-1), -1.0, 1.0))) * fps
        sp = np.concatenate([step[:1] * 0.0, step])                        # (W, S): into each frame
        out = np.zeros((len(bounds), shoulders.shape[1]))
        for g, (a, b) in enumerate(bounds):
            if b > a:
                out[g] = sp[a + 1:b + 1].max(axis=0)
        return out
    line_peak, own_peak = peak_turn(lines), peak_turn(own)
    whip = (line_peak > LINE_AXIS_DEG_S) & (line_peak > own_peak)
    # One way for the whole approach (recognition to the sustained key) of a side: switching at the
    # startle key, which the blend passes moving, would jump the hand's velocity there.
    approach = np.isin(seg_idx[bounds[:, 0]], toward)                          # (G,)
    whip[approach] = whip[approach].any(axis=0)
    seg = np.searchsorted(bounds[:, 0], np.arange(len(seg_idx)), "right") - 1
    return whip[seg]


def _around_shoulder(shoulders: np.ndarray, starts: np.ndarray, ends: np.ndarray, line: np.ndarray,
                     arm: np.ndarray, win: _Window, reach: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """(W, S, 3) the wrists' targets: the straight lines ``line`` (Section V-A-1), bent round the
    shoulder where a line passes close to it (:func:`_passes`, by its ``amount``).  The bent path points
    from the shoulder (``shoulders``, moving) the way the blended arm's wrist does (``arm``, (W, S, 3)
    from the blended shoulder: its rotations slerped, so its axis turns at the blend's pace) at a
    distance changing linearly from key to key: the shoulder-wrist axis never sweeps round in the frames
    where a straight line goes by (or passes inside the arm's fold), and the elbow's swivel, the blended
    arm's own (:func:`chain_pole`), is on the same axis.  Both paths meet the keys at the segments'
    ends, where the blended arm is the key's."""
    ps = _passes(shoulders, line, win.seg_idx, reach, bounds)
    # Not from the recognition key: there the hand leaves the mocap, moving, and the bend (which turns
    # with the blended arm) would set it off at a fraction of the mocap's pace.
    amount = np.where(ps.active, ps.amount, 0.0)[ps.seg] * (win.seg_idx > 0)[:, None]     # (W, S)
    if not np.any(amount > 0.0):
        return line
    da = np.linalg.norm(starts - shoulders, axis=-1)
    db = np.linalg.norm(ends - shoulders, axis=-1)
    dirs = unit(arm.reshape(-1, 3)).reshape(arm.shape)
    bent = shoulders + dirs * (da + win.w[:, None] * (db - da))[..., None]
    return line + amount[..., None] * (bent - line)


@dataclass
class _Body:
    """The window's body as the balance moves it (Section V-A-2): a horizontal shift of the pelvis ->
    the pose re-solved with the limbs' chains to their targets."""

    root_shift: np.ndarray          # (W, 3)
    hips: np.ndarray                # (W, 2, 3) both hips of the blended pose
    ankles: np.ndarray              # (W, 2, 3) the ankles' targets
    leg_len: np.ndarray             # (2,)
    own_drop: np.ndarray            # (W, 2) the soft drop of the blended pose's hips over the ankles' targets
    soft: np.ndarray                # (W,) 0 on and near the keys whose legs are the mocap's own, else 1
    chains_at: Callable[..., PoseState] | None = None

    def offset(self, shift_xy: np.ndarray) -> np.ndarray:
        """(W, 3) the pelvis offset of a horizontal shift (W, 2): legs never snap straight.  The body is
        let down by what the legs' soft reach asks beyond what the blended pose's own hips over the same
        ankle targets ask: nothing where the offset is nil (the keys, whose legs are the mocap's or the
        key pose's own, however near full stretch they are)."""
        off = self.root_shift.copy()
        off[:, :2] += shift_xy
        full = _soft_reach_drop(self.hips + off[:, None] - self.ankles, self.leg_len)
        drop = np.maximum(full.max(axis=1) * self.soft, (full - self.own_drop).max(axis=1))
        off[:, 2] -= np.maximum(drop, 0.0)
        return off

    def evaluate(self, shift_xy: np.ndarray, points_only: bool = False) -> PoseState:
        """The re-solved pose of a shift; ``points_only``: no bone's rotation delta kept (track nothing),
        for a state only measured."""
        return self.chains_at(self.offset(shift_xy), track=np.zeros(0, int) if points_only else None)


def _limb_chains(rig: PointRig, win: _Window, pts: _Points, paths: _Paths, fps: float) -> _Body:
    """The limbs' swivels (Section V-A-1): the blended limb's, turned onto the new root-end axis
    (:func:`chain_pole`), falling back on the keys' mid-joint directions (slerped) where the blended limb
    is straight; the elbows leaning where the hands pass close to the shoulders."""
    k, seg_idx, w = win.k, win.seg_idx, win.w
    bpts, moc_pts, after = pts.blended, pts.mocap, pts.after
    wrist_t = {s: paths.wrists[:, j] for j, s in enumerate(SIDES)}
    ankle_t = paths.ankles
    chains = {"arm": ("shoulder", "elbow", "wrist"), "leg": ("hip", "knee", "ankle")}
    # Legs never snap straight: where the body's offset takes a hip toward full stretch from its ankle's
    # target, the body is let down a little (by no more than the offset asks: not at all on the keys,
    # where the offset is nil).
    hips = bpts[:, [rig.role_point(f"hip_{s}") for s in SIDES]]
    leg_len = np.array([sum(rig.leg_lengths[s]) for s in SIDES])
    ankles = np.stack([ankle_t[s] for s in SIDES], axis=1)
    mocap_keys = [win.frames[0], win.frames[-1]] + ([win.startle_frame] if "st" in win.names else [])
    away = np.min(np.abs(win.frames[:, None] - np.array(mocap_keys)[None]), axis=1)
    body = _Body(paths.root_shift, hips, ankles, leg_len, _soft_reach_drop(hips - ankles, leg_len),
                 ease(away / (EDGE_S * fps)))
    off0 = body.offset(np.zeros((k, 2)))
    # Where the hands are the blended arm's (:func:`_paths`) they ride the body as the balance moves it
    # and lets it down: a hand fixed in the world while its shoulder shifts would turn the arm (and whip
    # it where the shift eases out at a key), and a straight (blocking) arm would be stretched onto its
    # reach, where the elbow flips.
    ride = paths.arm_blend.astype(float)
    wrist_t = {s: v - ride[:, j, None] * paths.root_shift for j, (s, v) in enumerate(wrist_t.items())}
    # All four chains at once (arm l, arm r, leg l, leg r), frame by frame: (W * 4, 3) rows.
    ids = np.array([[rig.role_point(f"{j}_{s}") for j in joints]
                    for joints in chains.values() for s in SIDES])
    nc = len(ids)
    root, mid, end = (bpts[:, ids[:, j]].reshape(-1, 3) for j in range(3))
    back = _key_mid_dirs(pts.keys, ids, win.ends_of, seg_idx, w)              # (W, 4, 3)
    if after.any():
        moc_after = moc_pts[after]
        back[after] = _mid_dirs(*(moc_after[:, ids[:, j]].reshape(-1, 3)
                                  for j in range(3))).reshape(-1, nc, 3)
    upper = np.array([(rig.arm_lengths if c == "arm" else rig.leg_lengths)[s][0]
                      for c in chains for s in SIDES])
    moved_root = root + np.repeat(off0, nc, axis=0)
    at_off0 = [wrist_t[s] + ride[:, j, None] * off0 for j, s in enumerate(SIDES)]
    tgt = np.stack(at_off0 + [ankle_t[s] for s in SIDES], axis=1).reshape(-1, 3)
    pole = chain_pole(root, mid, end, moved_root, tgt, back.reshape(-1, 3), np.tile(upper, k)[:, None])
    pole, moved_root = pole.reshape(k, nc, 3), moved_root.reshape(k, nc, 3)
    poles = {c: {s: pole[:, i * len(SIDES) + j] for j, s in enumerate(SIDES)} for i, c in enumerate(chains)}
    no_swivel = {s: np.zeros(k) for s in SIDES}
    body.chains_at = rig.chain_evaluator(k, wrist_targets=wrist_t, swivels=no_swivel, arm_poles=poles["arm"],
                                         ankle_targets=ankle_t, leg_poles=poles["leg"], outward=False,
                                         wrist_ride={s: ride[:, j] for j, s in enumerate(SIDES)})
    return body


@dataclass
class _ComDes:
    """``COM_des`` on every frame (Section V-A-2) and the support polygons it was kept inside."""

    des: np.ndarray                 # (W, 3)
    polys: np.ndarray               # (W, N, 2) padded support polygons
    counts: np.ndarray              # (W,) their vertex counts
    hung: np.ndarray                # (W,) frames whose polygons are the balanced pose's (a hung foot)


def _com_des(win: _Window, pts: _Points, paths: _Paths, state: PoseState, ground: float, max_h: float,
             mpu: float, fps: float) -> _ComDes:
    """COM_des: the keys' COMs blended as the poses are, inside the support polygon (or no further outside
    it than the mocap's own COM on that frame) until the mocap first steps after the impact (from there
    the feet step as the mocap's do, and the COM moves over them as the blend moves it).  The polygon
    changes at once where a heel or a toe leaves the floor: the correction is spread over the
    neighbouring frames (the largest one near, then smoothed), so the body does not jerk there.  (The
    synthesis eases the balance out on the key poses and the window's ends: :func:`_key_fade`.)"""
    k, steps, stance = win.k, win.steps, win.stance
    des = pts.weights @ paths.com
    clamp_until = min([st.a0 + 1 for st in steps.values() if st is not None], default=k)
    # A foot the mocap lifts for good (no landing before the return) hangs from its leg after the balance
    # (:func:`_hang_feet`): on those frames the support polygons are the balanced pose's, here only the
    # others' (and those of the frames COM_des is kept inside).
    hung = np.zeros(k, bool)
    for s in SIDES:
        if steps[s] is None:
            hung |= stance[s] < 1.0
    rows = ~hung | (np.arange(k) < clamp_until)
    polys, n_poly = _polygons({s: state.points[rows][:, pts.feet[s]] for s in SIDES}, ground, max_h)
    if not rows.all():
        polys, n_poly = _merge_polygons(np.zeros((k,) + polys.shape[1:]), np.zeros(k, int), rows, polys,
                                        n_poly)
    margin = padded_margins(des[:clamp_until, :2], polys[:clamp_until], n_poly[:clamp_until])
    # The margin kept: SYNTH_MARGIN_M, or the mocap's own where it is less (a walker's COM runs ahead of
    # its stance foot): the blend is never less balanced than the capture, and never pushed further.
    m_poly, m_n = _polygons({s: pts.mocap[:clamp_until, pts.feet[s]] for s in SIDES}, ground, max_h)
    own = padded_margins((pts.weights @ pts.mocap[:clamp_until])[:, :2], m_poly, m_n)
    keep = np.minimum(SYNTH_MARGIN_M / mpu, np.where(np.isnan(own), SYNTH_MARGIN_M / mpu, own))
    corr = np.zeros((k, 2))
    for f in np.flatnonzero(~(margin >= keep)):
        if n_poly[f] >= 3:
            corr[f] = clamp_into_polygon(des[f, :2], polys[f, :n_poly[f]], keep[f]) - des[f, :2]
    corr = _spread(corr, max(1, int(round(SPREAD_S * fps))))
    des[:, :2] += corr
    return _ComDes(des, polys, n_poly, hung)


def _key_fade(win: _Window, fps: float, size_m: float) -> np.ndarray:
    """(W,) how much of the balance's pelvis shift each frame takes (Section V-A-2): none on the key poses
    (the startle, the sustained pose and its hold, which the bake keys exactly), at the recognition (the
    mocap) nor in the return (the blend of two balanced poses, the held one and the mocap, whose arms
    then ride the body: a shift would stretch them onto their reach), eased in and out from each, so
    that the pelvis arrives at and leaves every key with its position and velocity continuous (a
    correction dropped in one frame pops).  The ease takes at least :data:`EDGE_S`, and long enough that
    a shift of ``size_m`` (m) adds at most :data:`.anticipation.PELVIS_EXTRA_M_S` to the pelvis's speed
    (an ease over ``L`` peaks at ``1.5 size / L``)."""
    idx = np.arange(win.k)
    keyed = np.isin(win.kinds, ("hold", "return")) | (idx == win.key_index["sus"]) | (idx == 0)
    if "st" in win.key_index:
        keyed[win.key_index["st"]] = True
    at = np.flatnonzero(keyed)
    gap = np.abs(win.frames[:, None] - win.frames[at][None, :]).min(axis=1)
    return ease(gap / (max(EDGE_S, 1.5 * size_m / PELVIS_EXTRA_M_S) * fps))


def _balance(rig: PointRig, weights: np.ndarray, body: _Body, state: PoseState, des: np.ndarray,
             mpu: float) -> tuple[PoseState, np.ndarray, int]:
    """Balance (Section V-A-2): the pelvis's horizontal shift, every frame at once (``err_bal`` only),
    from ``state`` (the unshifted pose's points).  The COM moves with the shift by about the fraction of
    the mass the shift carries (all but the feet; the knees about half): Newton steps on that Jacobian,
    each frame's slope then corrected from the COM's actual response to the last step (a secant).
    Returns the balanced state, the shifts (W, 2) and the number of steps."""
    k = len(des)
    carried = np.ones(len(weights))
    for s in SIDES:
        carried[rig.foot_mask[s]] = 0.0
        carried[rig.role_point(f"knee_{s}")] = 0.5
    frac = float(weights @ carried)
    slope = np.full(k, frac)
    shift = np.zeros((k, 2))
    r = (weights @ state.points)[:, :2] - des[:, :2]
    iterations = 0
    while np.max(np.abs(r)) * mpu >= BALANCE_TOL_M and iterations < BALANCE_ITERATIONS:
        step = -r / slope[:, None]
        shift += step
        state = body.evaluate(shift)
        r_new = (weights @ state.points)[:, :2] - des[:, :2]
        ss = np.sum(step * step, axis=1)
        moved = ss > (1e-7 / mpu) ** 2
        secant = np.sum((r_new - r) * step, axis=1) / np.where(moved, ss, 1.0)
        slope = np.where(moved, np.clip(secant, 0.3 * frac, 1.5 * frac), slope)
        r = r_new
        iterations += 1
    if iterations == 0:
        state = body.evaluate(shift)      # the first state was evaluated for its points only
    return state, shift, iterations


@single_blas_thread
def synthesize(model: RigModel, clip: PoseChannels, world: np.ndarray, fps: float, poses: AnticipationPoses,
               t: Timing, planted: dict[str, np.ndarray], ground: float,
               budget_return: bool = False) -> Synthesis:
    """The anticipation's channels on every frame from recognition to return (Section V-A).

    Args:
        model: the rig model.
        clip: the clip's channels (every frame); ``world``: its (F, B, 4, 4) world matrices.
        fps: frames per second.
        poses: the key poses (:func:`.anticipation.anticipate`).
        t: the timing (:func:`.timing.timing`).
        planted: side -> (F,) planted flags of the clip; ``ground``: floor height (world units).
        budget_return: lengthen the return as the displacement needs (:func:`_budget_return`); the
            window then ends later than ``t`` says, at ``Synthesis.timing.ret``, which the caller's
            markers and report must use.
    """
    mpu = model.metres_per_unit
    if budget_return:
        t = _budget_return(model, world, np.asarray(clip.frames, float), poses, t)
    max_h = HEIGHT_TOL_M / mpu         # the clip analysis' contact height (one polygon for both)
    win = _window(np.asarray(clip.frames, float), t, poses.startle is not None, planted, fps)
    win_world = world[win.sel]
    _look_ahead_steps(win, poses, model, win_world)
    swing = _swing_sources(win, poses, model, win_world)             # free feet landing after a step
    blend = _blend_pose(model, clip, win, win_world, poses, swing)   # the displacement map, the feet's bones
    pts = _window_points(model, world, win, win_world, blend, t)
    rig = pts.rig
    support = _support_side(pts, planted, win.first)                  # the root of the chain
    paths = _paths(rig, win, pts, support, fps, swing)                # the root's, ankles' and hands' paths
    body = _limb_chains(rig, win, pts, paths, fps)                    # the swivels, the chains to the paths
    state = body.evaluate(np.zeros((win.k, 2)), points_only=True)
    com_des = _com_des(win, pts, paths, state, ground, max_h, mpu, fps)
    # The key poses are balanced already and keyed exactly: the balance moves the pelvis only between
    # them, eased in and out (:func:`_key_fade`), so it never drops a shift in one frame.
    own = pts.weights @ state.points
    fade = _key_fade(win, fps, float(np.abs(com_des.des - own)[:, :2].max(initial=0.0)) * mpu)
    com_des.des[:, :2] = own[:, :2] + fade[:, None] * (com_des.des[:, :2] - own[:, :2])
    state, shift, iterations = _balance(rig, pts.weights, body, state, com_des.des, mpu)
    _even_forearm_twist(rig, state, win.seg_idx, win.w, paths.bounds)
    _hang_feet(rig, state, win)
    com = pts.weights @ state.points
    # The bones that moved rigidly with their parents keep the blend's channels: it is the rig's own pose
    # there, except at the ankles, whose orientations were set after its forward kinematics.
    pose = rig.to_channels(state, blend.pose, i=None, keep=np.setdiff1d(rig.rigid_bones(state), blend.ankles))
    feet_pts = {s: state.points[:, pts.feet[s]] for s in SIDES}
    polys, n_poly = com_des.polys, com_des.counts
    if com_des.hung.any():       # the hung feet's frames: their polygons again
        redo, n_redo = _polygons({s: p[com_des.hung] for s, p in feet_pts.items()}, ground, max_h)
        polys, n_poly = _merge_polygons(polys, n_poly, com_des.hung, redo, n_redo)
    margins = padded_margins(com[:, :2], polys, n_poly) * mpu
    blended = paths.arm_blend[np.isin(win.kinds, ("to_startle", "to_sustained"))].any(axis=0)
    return Synthesis(frames=win.frames, pose=pose, timing=t, support_side=support, key_frames=win.key_frames,
                     com=com, com_des=com_des.des, margin_m=margins, feet=feet_pts,
                     blended_hands=tuple(s for j, s in enumerate(SIDES) if blended[j]),
                     stats={"balance_shift_max_m": float(np.abs(shift).max() * mpu),
                            "balance_iterations": float(iterations),
                            "return_s": float((t.ret - t.hold_end) / t.fps)})


def _budget_return(model: RigModel, world: np.ndarray, frames_all: np.ndarray, poses: AnticipationPoses,
                   t: Timing) -> Timing:
    """The timing with a return as long as the displacement to undo needs (Section V-B,
    :func:`.timing.return_seconds`): the largest turn of a bone's orientation between the held
    sustained pose and the mocap at the hold's end, and the pelvis's (the root bone's) horizontal
    distance there; never shorter than ``t``'s own, clipped to the clip's end."""
    skel = model.skeleton
    held = world_matrices(skel, poses.sustained.pose)[0]
    moc = world[_nearest(frames_all, t.hold_end)]
    a, b = held[:, :3, :3], moc[:, :3, :3]
    a = a / np.linalg.norm(a, axis=-2, keepdims=True)
    b = b / np.linalg.norm(b, axis=-2, keepdims=True)
    cos = (np.einsum("bij,bij->b", a, b) - 1.0) / 2.0          # trace(a^T b) = cos of the turn
    turn = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())
    root = int(np.flatnonzero(np.asarray(skel.parents) < 0)[0])
    travel = float(np.linalg.norm(held[root, :2, 3] - moc[root, :2, 3]) * model.metres_per_unit)
    need = return_seconds(turn, travel)
    if need * t.fps <= t.ret - t.hold_end + 1e-9:
        return t
    return with_return(t, need, float(frames_all[-1]))


def _hang_feet(rig: PointRig, state: PoseState, win: _Window) -> None:
    """A foot the mocap lifts for good (no landing before the return) hangs from its leg as the blend has
    it while the mocap has it in the air: it turns with the re-solved shin (:func:`_hang_foot`)."""
    for s in SIDES:
        if win.steps[s] is None:
            _hang_foot(rig, state, s, 1.0 - win.stance[s])


def _polygons(feet: dict[str, np.ndarray], ground: float, max_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Each frame's support polygon of the foot points (side -> (F, K, 3)) low enough (Section IV), as
    :func:`.contact.support_polygons` gives them: (F, N, 2) padded, and (F,) vertex counts."""
    low = {s: (p[..., 2].min(axis=1) - ground) < max_height for s, p in feet.items()}
    return support_polygons(feet, low, ground=ground, max_height=max_height)


def _merge_polygons(polys: np.ndarray, counts: np.ndarray, rows: np.ndarray, new: np.ndarray,
                    new_counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Padded polygons (F, N, 2) and counts (F,) with the frames ``rows`` (F,) bool replaced by ``new``."""
    width = max(polys.shape[1], new.shape[1])
    out = np.empty((len(polys), width, 2))
    out[:, :polys.shape[1]] = polys
    if width > polys.shape[1]:
        out[:, polys.shape[1]:] = polys[:, -1:] if polys.shape[1] else 0.0
    sub = np.empty((len(new), width, 2))
    sub[:, :new.shape[1]] = new
    if width > new.shape[1]:
        sub[:, new.shape[1]:] = new[:, -1:] if new.shape[1] else 0.0
    out[rows] = sub
    counts = counts.copy()
    counts[rows] = new_counts
    return out, counts


def _mid_dirs(root: np.ndarray, mid: np.ndarray, end: np.ndarray) -> np.ndarray:
    """(K, 3) unit directions of mid joints (K, 3) off their root-end axes."""
    axis = unit(end - root)
    rel = mid - root
    return unit(rel - np.sum(rel * axis, axis=1, keepdims=True) * axis)


def _key_mid_dirs(key_pts: dict[str, np.ndarray], ids: np.ndarray, ends_of: list[str], seg_idx: np.ndarray,
                  w: np.ndarray) -> np.ndarray:
    """(W, C, 3) the keys' mid-joint directions of chains (point indices ``ids`` (C, 3): root, mid, end),
    slerped along the blend."""
    names = list(key_pts)
    pts = np.stack([key_pts[n] for n in names])                         # (N_keys, points, 3)
    c = len(ids)
    dirs = _mid_dirs(*(pts[:, ids[:, j]].reshape(-1, 3) for j in range(3))).reshape(len(names), c, 3)
    st = dirs[[names.index(n) for n in ends_of[:-1]]][seg_idx]
    en = dirs[[names.index(n) for n in ends_of[1:]]][seg_idx]
    return _slerp_dirs(st.reshape(-1, 3), en.reshape(-1, 3), np.repeat(w, c)).reshape(-1, c, 3)


def _local(frames: np.ndarray, clip_index: int, frames_all: np.ndarray) -> int:
    """Index into the window ``frames`` of the clip frame ``clip_index`` (clamped to the window)."""
    return int(np.clip(np.argmin(np.abs(frames - frames_all[clip_index])), 0, len(frames) - 1))


@dataclass
class _Layout:
    """Where the points of a :class:`.pose.PointRig` come from: joints (``heads``) at the heads of
    ``head_bones``; the model's attached points (``att``) and the feet's contact points (``feet``)
    at offsets in the frames of the bones that carry them."""

    n: int
    heads: np.ndarray
    head_bones: np.ndarray
    att: np.ndarray
    att_bones: np.ndarray
    att_offsets: np.ndarray      # (A, 3, 1)
    feet: np.ndarray
    feet_bones: np.ndarray
    feet_offsets: np.ndarray     # (K, 3)


def _point_layout(rig: PointRig, model: RigModel) -> _Layout:
    """The :class:`_Layout` of the points of ``rig`` (joints, attached and foot points)."""
    heads = [(i, rig.skel.index(name[5:])) for name, i in rig.index.items() if name.startswith("head:")]
    att = [(rig.index[name], b, off) for name, (b, off) in model.attachments.items()]
    feet = [(rig.index[f"foot_{s}:{nm}"], geo.bones[j], geo.offsets[j])
            for s, geo in model.feet.items() for j, nm in enumerate(geo.names)]

    def col(rows: list, j: int, dtype=int) -> np.ndarray:
        return np.array([r[j] for r in rows], dtype)

    return _Layout(len(rig.names), col(heads, 0), col(heads, 1), col(att, 0), col(att, 1),
                   col(att, 2, float).reshape(-1, 3, 1), col(feet, 0), col(feet, 1),
                   col(feet, 2, float).reshape(-1, 3))


def _frame_points(layout: _Layout, world: np.ndarray) -> np.ndarray:
    """(F, N, 3) the points of a rig laid out as ``layout`` on poses ``world`` (F, B, 4, 4)."""
    out = np.empty((len(world), layout.n, 3))
    out[:, layout.heads] = world[..., :3, 3][:, layout.head_bones]
    m = world[:, layout.att_bones, :3]
    out[:, layout.att] = (m[..., :3] @ layout.att_offsets)[..., 0] + m[..., 3]
    m = world[:, layout.feet_bones, :3]
    out[:, layout.feet] = np.einsum("fkij,kj->fki", m[..., :3], layout.feet_offsets) + m[..., 3]
    return out
