"""Motion synthesis: from the mocap to the startle, to the sustained pose, and back (Section V-A).

The anticipation is a displacement map over the moving mocap whose keys are the startle and sustained
poses (Fig. 6), blended with ease-in / ease-out weights:

* recognition -> startle -> sustained: each bone's local rotation is the mocap's times a displacement
  slerped from the identity to the startle's displacement to the sustained pose's;
* sustained -> hold end: the sustained pose is held (no collision: about 1/3 s);
* hold end -> return: slerp from the sustained pose back to the moving mocap, equal to it at the return.

Then, on every frame of the window:

* the support foot (the planted foot nearest the ground-projected COM at recognition) is the root of
  the chain: the body is translated so that it follows its own blended path (the mocap's foot path
  displaced toward the key poses' foot positions), and the other foot is locked on its blended path;
* each hand moves on a straight point-to-point path between its positions at the ends of each blend
  segment, with the elbow swivel interpolated between the two ends (arm IK chains, Section V-A-1);
* balance (Section V-A-2): ``COM_des`` runs on straight lines between the COMs of the segment ends, kept
  inside the support polygon of the frame, and the pelvis is moved horizontally to put the COM there
  (``err_bal`` only), the legs being IK chains to the feet; a vectorised Gauss-Newton over all frames
  at once solves it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .anticipation import AnticipationPoses, clamp_into_polygon, com_weights, foot_point_indices
from .contact import support_margin, support_polygon
from .fk import world_matrices
from .pose import SIDES, PointRig
from .rig import RigModel
from .rotations import normalise_quaternions, quaternion_multiply
from .skeleton import PoseChannels
from .timing import STARTLE_RANGE_S, Timing, ease
from .vec import unit

#: Balance keeps COM_des this far (m) inside the frame's support polygon (the key poses, already
#: balanced with a larger margin, are left as they are).
SYNTH_MARGIN_M: float = 0.005
#: The balance correction fades in over this long after recognition and out before the return (s).
EDGE_S: float = 0.1
#: A foot point counts as on the ground within this height (m) of the floor.
CONTACT_HEIGHT_M: float = 0.03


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


def slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions (..., 4) with weights broadcast over (...)."""
    q0 = normalise_quaternions(q0)
    q1 = normalise_quaternions(q1)
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    w = np.asarray(w, float)[..., None]
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    s = np.sin(theta)
    small = s < 1e-6
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(small, 1.0, s))
    b = np.where(small, w, np.sin(w * theta) / np.where(small, 1.0, s))
    return normalise_quaternions(a * q0 + b * q1)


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


def _blend_values(seg_idx: np.ndarray, w: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Linear blend per frame between per-segment start and end values (S, ...) with eased weights."""
    a, b = starts[seg_idx], ends[seg_idx]
    shape = (len(w),) + (1,) * (a.ndim - 1)
    return a + w.reshape(shape) * (b - a)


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

    def index_of(frame: float) -> int:
        return int(np.argmin(np.abs(frames_all - frame)))

    # Key frames: the poses are keyed on whole frames.
    i_p = index_of(round(t.sustain))
    key_frames = {"sustained": int(round(frames_all[i_p]))}
    startle_frame = None
    i_s = None
    if poses.startle is not None and t.startle is not None:
        i_s = index_of(_startle_key_frame(t))
        if frames_all[i_s] < frames_all[i_p]:
            startle_frame = float(frames_all[i_s])
            key_frames["startle"] = int(round(startle_frame))
        else:
            i_s = None
    segs = _segments(t, startle_frame)
    segs[-2].start = segs[-3].end = float(frames_all[i_p])  # the hold starts on the sustained key
    seg_idx, w = _phase(frames, segs)

    # ---- 1. Rotations: displacement map over the mocap, then hold, then return.
    q_clip = clip.rotation[sel]                         # (W, B, 4)
    l_clip = clip.location[sel]
    sus = poses.sustained.pose
    disp_p = quaternion_multiply(quat_conj(clip.rotation[i_p]), sus.rotation[0])
    dloc_p = sus.location[0] - clip.location[i_p]
    ident = np.zeros_like(disp_p)
    ident[..., 0] = 1.0
    if i_s is not None:
        disp_s = quaternion_multiply(quat_conj(clip.rotation[i_s]), poses.startle.rotation[0])
        dloc_s = poses.startle.location[0] - clip.location[i_s]
        q_starts = np.stack([ident, disp_s, ident, ident])
        q_ends = np.stack([disp_s, disp_p, ident, ident])
        l_starts = np.stack([np.zeros_like(dloc_p), dloc_s, dloc_p, dloc_p])
        l_ends = np.stack([dloc_s, dloc_p, dloc_p, dloc_p])
    else:
        q_starts = np.stack([ident, ident, ident])
        q_ends = np.stack([disp_p, ident, ident])
        l_starts = np.stack([np.zeros_like(dloc_p), dloc_p, dloc_p])
        l_ends = np.stack([dloc_p, dloc_p, dloc_p])
    kinds = [sg.kind for sg in segs]
    rot = np.empty_like(q_clip)
    loc = np.empty_like(l_clip)
    for i, kind in enumerate(kinds):
        m = seg_idx == i
        if not m.any():
            continue
        wm = np.broadcast_to(w[m][:, None], (int(m.sum()), q_clip.shape[1]))
        if kind == "hold":
            rot[m] = sus.rotation[0]
            loc[m] = sus.location[0]
        elif kind == "return":
            rot[m] = slerp(np.broadcast_to(sus.rotation[0], q_clip[m].shape), q_clip[m], wm)
            loc[m] = sus.location[0] + w[m][:, None, None] * (l_clip[m] - sus.location[0])
        else:
            shape = q_clip[m].shape
            d = slerp(np.broadcast_to(q_starts[i], shape), np.broadcast_to(q_ends[i], shape), wm)
            rot[m] = quaternion_multiply(q_clip[m], d)
            loc[m] = l_clip[m] + l_starts[i] + w[m][:, None, None] * (l_ends[i] - l_starts[i])
    blended = PoseChannels(frames.copy(), loc, normalise_quaternions(rot), clip.scale[sel].copy())
    bworld = world_matrices(skel, blended)

    # ---- 2. Key positions of feet, wrists and COM at the segment ends.
    key_world = {"rec": world[sel[0]], "ret": world[sel[-1]],
                 "sus": world_matrices(skel, sus)[0]}
    if i_s is not None:
        key_world["st"] = world_matrices(skel, poses.startle)[0]
    ends_of = (["rec", "st", "sus", "sus", "ret"] if i_s is not None else ["rec", "sus", "sus", "ret"])

    def key_rig(name: str) -> PointRig:
        from .anticipation import point_rig

        return point_rig(model, key_world[name])

    rigs = {n: key_rig(n) for n in set(ends_of)}
    rig = PointRig(skel, model.role_map, bworld, model.point_rig_attachments(bworld[0]))
    # The attached points follow their bones on every frame: rebuild them per frame.
    _attach_frames(rig, model, bworld)
    mocap_rig = PointRig(skel, model.role_map, world[sel], model.point_rig_attachments(world[sel[0]]))
    _attach_frames(mocap_rig, model, world[sel])
    weights = com_weights(rig, model)

    def pts_of(r: PointRig) -> np.ndarray:
        return r.frame_positions if len(r.frame_positions) > 1 else r.positions[None]

    # Support foot: the planted foot nearest the projected COM at recognition.
    com_rec = weights @ pts_of(rigs["rec"])[0]
    fidx = foot_point_indices(rig)
    dist = {}
    for s in SIDES:
        a = rigs["rec"].positions[rig.role_point(f"ankle_{s}")]
        dist[s] = np.linalg.norm((a - com_rec)[:2]) - (1e3 if planted[s][sel[0]] else 0.0)
    support = min(dist, key=dist.get)

    # Blended paths (displacements of the mocap toward the keys) for ankles; straight lines for wrists.
    def blend_path(point: str, straight: bool) -> np.ndarray:
        pi = rig.index[point] if point in rig.index else rig.role_point(point)
        moc = mocap_rig.frame_positions[:, pi]
        vals = {n: rigs[n].positions[pi] for n in rigs}
        starts = np.stack([vals[a] for a in ends_of[:-1]])
        ends = np.stack([vals[b] for b in ends_of[1:]])
        if straight:
            return _blend_values(seg_idx, w, starts, ends)
        # Displacement of the moving mocap toward the key positions, as the rotations do.
        moc_key = {"rec": moc[0], "ret": moc[-1], "sus": moc[_local(frames, i_p, frames_all)]}
        if i_s is not None:
            moc_key["st"] = moc[_local(frames, i_s, frames_all)]
        out = np.empty((len(frames), 3))
        for i, kind in enumerate(kinds):
            m = seg_idx == i
            a_name, b_name = ends_of[i], ends_of[i + 1]
            da = vals[a_name] - moc_key[a_name] if kind != "return" else None
            db = vals[b_name] - moc_key[b_name] if kind != "return" else None
            if kind == "hold":
                out[m] = vals["sus"]
            elif kind == "return":
                out[m] = vals["sus"] + w[m][:, None] * (moc[m] - vals["sus"])
            else:
                out[m] = moc[m] + da + w[m][:, None] * (db - da)
        return out

    ankle_t = {s: blend_path(f"ankle_{s}", straight=False) for s in SIDES}
    wrist_t = {s: blend_path(f"wrist_{s}", straight=True) for s in SIDES}
    # The elbow's swivel (Section V-A-1): its direction off the shoulder-wrist axis is interpolated
    # (spherically) from one key to the next and given to the arm IK as its pole with zero swivel, so the
    # elbow turns smoothly about the arm and meets each key exactly; an angle about one fixed pole
    # (straight down) would jump wherever the arm's axis passes close to that pole.  The knees likewise.

    def mid_joint_poles(chain: tuple[str, str, str]) -> dict[str, np.ndarray]:
        out = {}
        for s in SIDES:
            offs = {}
            for n, r in rigs.items():
                root, mid, end = (r.positions[r.role_point(f"{j}_{s}")] for j in chain)
                axis = unit(end - root)
                o = (mid - root) - np.dot(mid - root, axis) * axis
                offs[n] = o / max(np.linalg.norm(o), 1e-12)
            st = np.stack([offs[a] for a in ends_of[:-1]])
            en = np.stack([offs[b] for b in ends_of[1:]])
            out[s] = _slerp_dirs(st[seg_idx], en[seg_idx], w)
        return out

    arm_pole = mid_joint_poles(("shoulder", "elbow", "wrist"))
    leg_pole = mid_joint_poles(("hip", "knee", "ankle"))
    swivel = {s: np.zeros(len(frames)) for s in SIDES}
    # Root at the support foot: translate the body so its support ankle follows its blended path.
    a_pt = rig.role_point(f"ankle_{support}")
    root_shift = ankle_t[support] - rig.frame_positions[:, a_pt]

    # ---- 3. COM_des on straight lines between the segment ends' COMs, inside the support polygon.
    coms = {n: weights @ rigs[n].positions for n in rigs}
    des = _blend_values(seg_idx, w, np.stack([coms[a] for a in ends_of[:-1]]),
                        np.stack([coms[b] for b in ends_of[1:]]))
    k = len(frames)

    def evaluate(shift_xy: np.ndarray):
        off = root_shift.copy()
        off[:, :2] += shift_xy
        return rig.evaluate(k, pelvis_offset=off, wrist_targets=wrist_t, swivels=swivel,
                            arm_poles=arm_pole, fix_feet=True, ankle_targets=ankle_t,
                            outward=False, leg_poles=leg_pole)

    state = evaluate(np.zeros((k, 2)))
    polys = []
    for f in range(k):
        feet = {s: state.points[f:f + 1, fidx[s]] for s in SIDES}
        low = {s: np.array([feet[s][0, :, 2].min() - ground < CONTACT_HEIGHT_M / mpu]) for s in SIDES}
        poly = support_polygon(feet, low, 0, ground=ground, max_height=CONTACT_HEIGHT_M / mpu)
        polys.append(poly)
        if len(poly) >= 3:
            # The window's first and last frames are the mocap itself: the correction fades in and out.
            fade = float(ease(min(frames[f] - frames[0], frames[-1] - frames[f]) / (EDGE_S * fps)))
            des[f, :2] += fade * (clamp_into_polygon(des[f, :2], poly, SYNTH_MARGIN_M / mpu) - des[f, :2])
    # ---- 4. Balance: Gauss-Newton on the pelvis's horizontal shift, every frame at once (err_bal only).
    shift = np.zeros((k, 2))
    eps = 1e-4 / mpu
    for _ in range(4):
        c0 = np.einsum("n,knj->kj", weights, evaluate(shift).points)[:, :2]
        r = c0 - des[:, :2]
        jac = np.empty((k, 2, 2))
        for j in range(2):
            d = np.zeros((k, 2))
            d[:, j] = eps
            jac[:, :, j] = (np.einsum("n,knj->kj", weights, evaluate(shift + d).points)[:, :2] - c0) / eps
        a, b, c, d = jac[:, 0, 0] + 1e-9, jac[:, 0, 1], jac[:, 1, 0], jac[:, 1, 1] + 1e-9
        det = a * d - b * c
        step = np.stack([d * r[:, 0] - b * r[:, 1], a * r[:, 1] - c * r[:, 0]], axis=1) / det[:, None]
        shift -= step
        if np.max(np.abs(r)) * mpu < 1e-4:
            break
    state = evaluate(shift)
    com = np.einsum("n,knj->kj", weights, state.points)
    pose = rig.to_channels(state, blended, i=None)
    margins = np.array([support_margin(com[f, :2], polys[f]) if len(polys[f]) >= 3 else np.nan
                        for f in range(k)]) * mpu
    feet_pts = {s: state.points[:, fidx[s]] for s in SIDES}
    return Synthesis(frames=frames, pose=pose, timing=t, support_side=support, key_frames=key_frames,
                     com=com, com_des=des, margin_m=margins, feet=feet_pts,
                     stats={"balance_shift_max_m": float(np.abs(shift).max() * mpu)})


def _startle_key_frame(t: Timing) -> float:
    """The whole frame nearest the startle peak whose time after recognition stays in 130-180 ms."""
    lo = t.recognize + STARTLE_RANGE_S[0] * t.fps
    hi = t.recognize + STARTLE_RANGE_S[1] * t.fps
    f = float(np.clip(round(t.startle), np.ceil(lo - 1e-9), np.floor(hi + 1e-9)))
    return f if lo - 1e-9 <= f <= hi + 1e-9 else float(round(t.startle))


def _local(frames: np.ndarray, clip_index: int, frames_all: np.ndarray) -> int:
    """Index into the window ``frames`` of the clip frame ``clip_index`` (clamped to the window)."""
    return int(np.clip(np.argmin(np.abs(frames - frames_all[clip_index])), 0, len(frames) - 1))


def _attach_frames(rig: PointRig, model: RigModel, world: np.ndarray) -> None:
    """Give a multi-frame rig the per-frame positions of its attached points (they ride their bones)."""
    att = model.attached_points(world)
    for name, p in att.items():
        rig.frame_positions[:, rig.index[name]] = p
    for s, geo in model.feet.items():
        fp = geo.world(world)
        for j, n in enumerate(geo.names):
            rig.frame_positions[:, rig.index[f"foot_{s}:{n}"]] = fp[:, j]
    rig.positions = rig.frame_positions[0]
