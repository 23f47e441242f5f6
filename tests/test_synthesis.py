"""Motion synthesis on real clips (Sections V-A and V-B): mocap -> startle -> sustained pose -> mocap.

Every check runs on real captures imported by Blender's own BVH importer, at the clip's own rate and
resampled to 24, 30, 60 and 120 fps.  Resampling is Blender's: the scene's frame rate is set first and
the BVH imported with ``use_fps_scale=True``, so the keys land on the scene's timeline at the file's own
frame time (0.008333 s, 0.033333 s) and :func:`..adapters.analysis.analyse` reads the action on whole
scene frames, exactly what a user who imports a 120 Hz capture into a 24 fps scene gets (the same on
4.2 and 5.0; it agrees with reading the 120 fps action at fractional frames to 0.6 degrees, the
difference being the file's 120.0048 Hz against 120 Hz over the clip).

The threats come at the head from the front and the sides (azimuth relative to the character's facing
on the impact frame), at 23-30 m/s, size 0.3-0.8, TTC 0.4-0.6 s, with and without the startle, on
frames where the character stands.  Everything is measured on forward kinematics of
``Synthesis.pose`` (the channels the bake writes), in metres, seconds and degrees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from conftest import CLIPS, clip_path, reset_blender

from anticipation_addon.core.anticipation import anticipate
from anticipation_addon.core.contact import support_margins
from anticipation_addon.core.fk import world_matrices
from anticipation_addon.core.synthesis import synthesize
from anticipation_addon.core.threat import Threat, aim_direction, mass_from_size, radius_from_size
from anticipation_addon.core.timing import HOLD_S, RETURN_MAX_S, RETURN_S, SLACK_S, STARTLE_RANGE_S, timing

FPS = (24, 30, 60, 120)
CMU = "cmu_131_01_start_walk_stop_3dsmax"   # 120 Hz: stance (both feet still 0.3-0.8 s), then walks
EYES = "eyesjapan_fighting-01-provocation-takiguchi"   # 30 Hz: fighting taunt, stands 9.9-11.3 s

#: The ground-projected COM must be this far (m) inside the support polygon (strictly inside).
COM_MARGIN_M = 0.0
#: A planted foot may travel this much (m) more than the mocap's own foot over a planted run: real
#: mocap feet slide (3-14 cm over a stance on these clips: capture jitter and the foot rolling), so the
#: bound is relative to the mocap's own travel.  The issue's number.
FOOT_SLIDE_M = 0.01
#: A mocap foot is still when its points stay within this (m) of where they were ...
STILL_M = 0.001
#: ... and then ours stays within this (m).
STILL_SLIDE_M = 0.01
#: Hands on straight point-to-point paths (Section V-A-1): the wrist within this (m) of the segment.
LINE_M = 0.01
#: Velocity spikes.  The mocap's own largest per-frame change (mapped bones, the window and a quarter
#: second either side) times SPIKE_FACTOR, or plus what a fast defensive movement adds, SPIKE_DEG_S
#: degrees per second: the fastest motion the blend itself makes on these clips is a blocking arm
#: returning to the mocap in RETURN_S = 0.3 s, 1000-1250 deg/s at every frame rate, while a
#: discontinuity turns a joint by the same angle per frame whatever the rate (54 deg in one frame at
#: 120 fps is 6500 deg/s).  The bound is the issue's "comparable to the mocap's own", in seconds.
SPIKE_FACTOR = 1.5
SPIKE_DEG_S = 1500.0
#: At a seam the eased weights have zero slope, so the change on the seam frame may exceed the change one
#: frame either side only by the mocap's own excess there plus this (deg per frame at 30 fps, scaled
#: with 30 / fps: the first eased frame of a large, short blend moves that much).
SEAM_DEG_30 = 2.0
#: Smooth motion converges with the frame rate; a spike does not.  Peak angular speed of a bone at
#: 120 fps <= this factor times its peak at 24 fps, plus SPEED_SLACK_DEG_S ...
FPS_SPEED_FACTOR = 1.5
FPS_SPEED_SLACK_DEG_S = 100.0
#: ... and <= this factor times its peak at 60 fps, plus the same: at 60 fps the motion is resolved
#: (smooth motion gains at most 6% from 60 to 120 fps on these cases), a burst a few 120 fps frames wide
#: is not (the Eyes right upper arm whipping round its shoulder at 1760 deg/s peaked at 1360 at 60 fps).
FPS_SPEED_FACTOR_60 = 1.15


@dataclass(frozen=True)
class Case:
    """One threat at the head: azimuth/elevation (deg, relative to the facing), m/s, size, s, startle."""

    clip: str
    impact_s: float     # time of the impact from the clip's first frame, seconds
    azimuth: float
    elevation: float
    speed: float
    size: float
    ttc: float
    startle: bool

    @property
    def id(self) -> str:
        side = "front" if abs(self.azimuth) < 30 else ("left" if self.azimuth > 0 else "right")
        who = "cmu" if self.clip == CMU else "eyes"
        return f"{who}-{side}{self.azimuth:+.0f}-ttc{self.ttc:g}-{'startle' if self.startle else 'nostartle'}"


# CMU 131: impact at 0.79 s (frame 96 at 120 fps, 20 at 24 fps): both feet planted from recognition to
# impact; the mocap steps off with the left foot 0.04 s after the impact.
# Eyes provocation: impact at 10.5 s (frame 316 at 30 fps): both feet planted over the whole window.
# Both instants are whole frames at 24 and 120 fps.
CASES: tuple[Case, ...] = (
    Case(CMU, 95 / 120, 0.0, 5.0, 26.0, 0.5, 0.5, True),
    Case(CMU, 95 / 120, 80.0, 0.0, 30.0, 0.8, 0.4, False),
    Case(CMU, 95 / 120, -70.0, 10.0, 23.0, 0.3, 0.6, True),
    Case(EYES, 10.5, 0.0, 0.0, 26.0, 0.5, 0.5, True),
    Case(EYES, 10.5, 90.0, 5.0, 28.0, 0.7, 0.45, False),
    Case(EYES, 10.5, -60.0, 0.0, 24.0, 0.4, 0.6, True),
)

def params(items: list[tuple[tuple, str]]) -> list:
    """``pytest.param`` for each (values, id)."""
    return [pytest.param(*values, id=pid) for values, pid in items]


def grid() -> list:
    return params([((c, f), f"{c.id}-{f}fps") for c in CASES for f in FPS])


# ----------------------------------------------------------------------------------------------------
# Fixtures: each clip imported once per frame rate, each threat synthesised once per frame rate


@dataclass
class Clip:
    """A clip's motion at one frame rate, read by the add-on's own analysis (pure numpy from here)."""

    name: str
    fps: float
    model: object
    pose: object
    world: np.ndarray
    planted: dict[str, np.ndarray]
    ground: float

    @property
    def frames(self) -> np.ndarray:
        return self.pose.frames


def load_clip(name: str, fps: int) -> Clip:
    """Import ``name`` into a scene at ``fps`` (Blender rescales the keys) and analyse it."""
    import bpy

    from anticipation_addon.adapters.analysis import analyse

    path = clip_path(name)
    reset_blender()
    scene = bpy.context.scene
    if fps == CLIPS[name]["fps"]:   # the clip's own rate (120.0048 Hz is the file's 0.008333 s)
        bpy.ops.import_anim.bvh(filepath=str(path), update_scene_fps=True, update_scene_duration=True)
    else:
        scene.render.fps, scene.render.fps_base = int(fps), 1.0
        bpy.ops.import_anim.bvh(filepath=str(path), use_fps_scale=True, update_scene_fps=False,
                                update_scene_duration=True)
    a = analyse(bpy.context.object, scene)
    assert a.fps == pytest.approx(fps, rel=1e-4)
    return Clip(name, a.fps, a.model, a.data.pose, a.world, a.support.planted, a.support.ground)


@dataclass
class Run:
    """One threat synthesised on one clip at one frame rate, with what the checks look at."""

    case: Case
    clip: Clip
    threat: Threat
    poses: object
    timing: object
    syn: object
    sel: np.ndarray          # indices into the clip's frames of the synthesised window
    world: np.ndarray        # (W, B, 4, 4) FK of Synthesis.pose
    full_rotation: np.ndarray   # (F, B, 4) the clip with the window replaced: what the bake plays

    @property
    def fps(self) -> float:
        return self.clip.fps

    @property
    def mpu(self) -> float:
        return self.clip.model.metres_per_unit

    def index(self, frame: float) -> int:
        """Index into the window of a whole frame."""
        hit = np.flatnonzero(np.abs(self.syn.frames - frame) < 1e-6)
        assert len(hit) == 1, f"frame {frame} is not in the window {self.syn.frames[[0, -1]]}"
        return int(hit[0])


def make_threat(clip: Clip, case: Case, impact: float, ttc: float | None = None) -> Threat:
    fi = int(np.argmin(np.abs(clip.frames - impact)))
    model = clip.model
    facing, left = model.frame(clip.world[fi:fi + 1])
    head = model.points(clip.world[fi:fi + 1])["head"][0]
    come_from = aim_direction(case.azimuth, case.elevation, facing[0], left[0])
    return Threat(collision_point=head, direction=-come_from, speed=case.speed,
                  radius=radius_from_size(case.size), mass=mass_from_size(case.size), size=case.size,
                  ttc=case.ttc if ttc is None else ttc, impact_frame=int(impact), startle=case.startle,
                  metres_per_unit=model.metres_per_unit)


def impact_frame(clip: Clip, case: Case) -> int:
    return int(np.floor(clip.frames[0] + case.impact_s * clip.fps + 0.5))


def synthesise(clip: Clip, case: Case, ttc: float | None = None) -> Run:
    impact = impact_frame(clip, case)
    threat = make_threat(clip, case, impact, ttc)
    poses = anticipate(clip.model, clip.pose, clip.world, clip.fps, threat, clip.planted, clip.ground)
    t = timing(impact, clip.fps, threat.ttc, startle=case.startle, first_frame=clip.frames[0],
               last_frame=clip.frames[-1])
    syn = synthesize(clip.model, clip.pose, clip.world, clip.fps, poses, t, clip.planted, clip.ground,
                     budget_return=True)
    sel = np.flatnonzero(np.isin(clip.frames, syn.frames))
    assert len(sel) == len(syn.frames)
    full = clip.pose.rotation.copy()
    full[sel] = syn.pose.rotation
    return Run(case, clip, threat, poses, t, syn, sel, world_matrices(clip.model.skeleton, syn.pose), full)


@pytest.fixture(scope="module")
def clips():
    cache: dict[tuple[str, int], Clip] = {}

    def get(name: str, fps: int) -> Clip:
        if (name, fps) not in cache:
            cache[(name, fps)] = load_clip(name, fps)
        return cache[(name, fps)]

    return get


@pytest.fixture(scope="module")
def runs(clips):
    cache: dict[tuple[Case, int], Run] = {}

    def get(case: Case, fps: int) -> Run:
        if (case, fps) not in cache:
            cache[(case, fps)] = synthesise(clips(case.clip, fps), case)
        return cache[(case, fps)]

    return get


# ----------------------------------------------------------------------------------------------------
# Measures


def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle (degrees) between unit quaternions (..., 4), sign-blind."""
    d = np.abs(np.sum(a * b, axis=-1)).clip(0.0, 1.0)
    return np.degrees(2.0 * np.arccos(d))


def mapped_bones(model) -> tuple[list[str], np.ndarray]:
    names = [b for bones in model.role_map.values() for b in bones]
    return names, np.array([model.skeleton.index(b) for b in names], int)


def planted_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) index ranges of the True runs of ``mask`` (stop exclusive)."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(np.diff(m.astype(int)))
    return list(zip(edges[0::2].tolist(), edges[1::2].tolist(), strict=True))


def travel(points: np.ndarray) -> float:
    """Largest distance of any of a foot's points (F, K, 3) from where it was on the first frame."""
    return float(np.linalg.norm(points - points[:1], axis=-1).max())


def segments(run: Run) -> list[tuple[str, float, float]]:
    """The blend segments (name, start frame, end frame) as the bake lays them on the timeline."""
    t, keys = run.syn.timing, run.syn.key_frames
    marks = [("recognize", t.recognize)]
    if "startle" in keys:
        marks.append(("startle", float(keys["startle"])))
    marks += [("sustain", float(keys["sustained"])), ("hold_end", t.hold_end), ("return", t.ret)]
    return [(f"{a}->{b}", fa, fb) for (a, fa), (b, fb) in zip(marks[:-1], marks[1:], strict=True)]


# ----------------------------------------------------------------------------------------------------
# Timing on the timeline (Section V-B, Fig. 6): the key frames the bake writes, in seconds


@pytest.mark.parametrize(("case", "fps"), grid())
def test_phases_fall_at_the_right_times_at_every_frame_rate(runs, case, fps):
    run = runs(case, fps)
    t, keys, frames = run.timing, run.syn.key_frames, run.syn.frames
    f = run.fps
    impact = impact_frame(run.clip, case)
    # Recognition TTC seconds before the impact; the window starts on the first whole frame after it.
    assert (impact - t.recognize) / f == pytest.approx(case.ttc, abs=0.5 / f)
    assert 0.0 <= frames[0] - t.recognize < 1.0
    # The startle peaks 130-180 ms after recognition (Cooke et al.), on its key frame.
    if case.startle:
        assert "startle" in keys, "no startle key although the threat startles"
        delay = (keys["startle"] - t.recognize) / f
        assert STARTLE_RANGE_S[0] <= delay <= STARTLE_RANGE_S[1], (
            f"startle key frame {keys['startle']} is {delay * 1000:.1f} ms after recognition "
            f"{t.recognize:.3f} at {f:g} fps")
    else:
        assert "startle" not in keys
    # The sustained pose is keyed "just in time": before the impact, by at most the slack and a frame.
    lead = (impact - keys["sustained"]) / f
    assert 0.0 < lead <= SLACK_S + 1.0 / f + 1e-9, f"sustained key {lead * 1000:.1f} ms before the impact"
    # Nothing collides: hold about 1/3 s, then return.
    assert (t.hold_end - impact) / f == pytest.approx(HOLD_S, abs=0.5 / f)
    # The return takes at least RETURN_S, longer where the displacement needs it (at most RETURN_MAX_S
    # or to the clip's end): the synthesis's own timing says how long, and its window ends there.
    ts = run.syn.timing
    assert ts.hold_end == t.hold_end and ts.recognize == t.recognize
    back = (ts.ret - ts.hold_end) / f
    clip_end = float(run.clip.frames[-1])
    assert RETURN_S - 0.5 / f <= back <= RETURN_MAX_S + 0.5 / f or ts.ret == clip_end
    assert ts.ret > ts.hold_end > impact
    assert ts.ret - 1e-9 <= frames[-1] < ts.ret + 1.0 and frames[-1] > ts.hold_end


@pytest.mark.parametrize(("fps", "ttc"), params(
    [((f, t), f"{f}-{t}") for f in FPS for t in (0.40, 0.4375, 0.45, 0.50, 0.5045, 0.55, 0.5625, 0.60)]))
def test_startle_key_is_130_to_180_ms_after_recognition_for_any_ttc(clips, fps, ttc):
    """The startle key frame is a whole frame: at 24 fps only 1.2 frames fit in 130-180 ms."""
    case = CASES[0]
    run = synthesise(clips(case.clip, fps), case, ttc=ttc)
    delay = (run.syn.key_frames["startle"] - run.timing.recognize) / run.fps
    assert STARTLE_RANGE_S[0] - 1e-9 <= delay <= STARTLE_RANGE_S[1] + 1e-9, (
        f"TTC {ttc} s at {fps} fps: recognition at frame {run.timing.recognize:.3f}, startle keyed on "
        f"frame {run.syn.key_frames['startle']}, {delay * 1000:.1f} ms after it")


# ----------------------------------------------------------------------------------------------------
# Key poses


@pytest.mark.parametrize(("case", "fps"), grid())
def test_sustained_pose_is_keyed_and_held_through_the_impact(runs, case, fps):
    run = runs(case, fps)
    sus = run.poses.sustained.pose.rotation[0]
    impact = impact_frame(run.clip, case)
    for label, frame in (("sustained key", run.syn.key_frames["sustained"]), ("impact", impact)):
        err = angles_deg(run.syn.pose.rotation[run.index(frame)], sus)
        worst = int(np.argmax(err))
        assert err.max() <= 0.01, (f"{label} frame {frame}: {run.clip.model.skeleton.names[worst]} is "
                                   f"{err[worst]:.4f} deg off the sustained pose")


@pytest.mark.parametrize(("case", "fps"), grid())
def test_sustained_elbows_stay_within_table_i(runs, case, fps):
    """Table I: the elbow flexes at most 150 deg in the sustained pose.  Block moves a wrist the rules
    would put nearer its shoulder than that allows out along its line (a threat from the side at the
    Eyes frame held the left wrist 12 cm from the shoulder, the elbow flexed 160 deg)."""
    run = runs(case, fps)
    model = run.clip.model
    world = world_matrices(model.skeleton, run.poses.sustained.pose)[0]
    for side in "lr":
        p = {r: world[model.skeleton.index(model.role_map[f"{r}_{side}"][0]), :3, 3]
             for r in ("shoulder", "elbow", "wrist")}
        upper, fore = p["shoulder"] - p["elbow"], p["wrist"] - p["elbow"]
        cos = np.dot(upper, fore) / (np.linalg.norm(upper) * np.linalg.norm(fore))
        inner = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        assert 180.0 - inner <= 150.0 + 0.01, f"elbow_{side} flexed {180.0 - inner:.1f} deg (Table I: 150)"


@pytest.mark.parametrize(("case", "fps"), grid())
def test_return_frame_is_the_original_mocap(runs, case, fps):
    run = runs(case, fps)
    j = run.sel[-1]
    err = angles_deg(run.syn.pose.rotation[-1], run.clip.pose.rotation[j])
    worst = int(np.argmax(err))
    assert err.max() <= 1e-4, (f"return frame {run.syn.frames[-1]:g} (timing.ret {run.timing.ret:.3f}): "
                               f"{run.clip.model.skeleton.names[worst]} {err[worst]:.4f} deg off the mocap")
    height = run.clip.model.height_m / run.mpu
    loc = np.abs(run.syn.pose.location[-1] - run.clip.pose.location[j]).max()
    assert loc <= 1e-6 * height, f"location {loc * run.mpu * 1000:.3f} mm off the mocap on the return frame"


# ----------------------------------------------------------------------------------------------------
# Balance and feet


@pytest.mark.parametrize(("case", "fps"),
                         grid())
def test_com_stays_inside_the_support_polygon_from_recognition_to_impact(runs, case, fps):
    run = runs(case, fps)
    impact = impact_frame(run.clip, case)
    upto = run.syn.frames <= impact
    margin = run.syn.margin_m[upto]
    assert not np.isnan(margin).any(), (
        f"frames {run.syn.frames[upto][np.isnan(margin)]} have no foot on the ground")
    # Measured independently on FK of the written channels and of the mocap on the same frames: the COM
    # of the segment model and the hull of the foot points within 5 cm of the floor (the clip analysis'
    # contact height).  Inside the polygon, or (a walker's COM runs ahead of its stance foot) no further
    # outside it than the mocap's own COM on that frame (issue 11's balance bound), to a millimetre.
    model, ground = run.clip.model, run.clip.ground

    def margins(world: np.ndarray) -> np.ndarray:
        feet = model.foot_points(world)
        low = {s: (p[..., 2].min(axis=1) - ground) * run.mpu < 0.05 for s, p in feet.items()}
        return support_margins(model.com(world)[:, :2], feet, low, ground, 0.05 / run.mpu)[upto] * run.mpu

    ours, theirs = margins(run.world), margins(run.clip.world[run.sel])
    assert not np.isnan(ours).any()
    short = np.minimum(COM_MARGIN_M, np.nan_to_num(theirs, nan=COM_MARGIN_M)) - 0.001 - ours
    assert short.max() <= 0.0, (
        f"FK: COM {-ours[np.argmax(short)] * 100:.1f} cm outside the support polygon on frame "
        f"{run.syn.frames[upto][np.argmax(short)]:g} (the mocap's: {-theirs[np.argmax(short)] * 100:.1f} cm)")


@pytest.mark.parametrize(("case", "fps"), grid())
def test_planted_feet_do_not_slide_more_than_the_mocap(runs, case, fps):
    run = runs(case, fps)
    model, mpu = run.clip.model, run.mpu
    ours = model.foot_points(run.world)
    mocap = model.foot_points(run.clip.world[run.sel])
    problems = []
    for s in ("l", "r"):
        for i0, i1 in planted_runs(run.clip.planted[s][run.sel]):
            if i1 - i0 < 2:
                continue
            got, own = travel(ours[s][i0:i1]) * mpu, travel(mocap[s][i0:i1]) * mpu
            if got > own + FOOT_SLIDE_M:
                problems.append(f"{s} foot planted on frames {run.syn.frames[i0]:g}-"
                                f"{run.syn.frames[i1 - 1]:g} travels {got * 100:.1f} cm, the mocap's "
                                f"{own * 100:.1f} cm")
            # Where the mocap foot is still, ours stays within a centimetre.
            for a in range(i0, i1 - 1):
                d = np.linalg.norm(mocap[s][a:i1] - mocap[s][a], axis=-1).max(axis=1) * mpu
                b = a + int(np.argmax(d >= STILL_M)) if (d >= STILL_M).any() else i1
                if b - a >= 2:
                    moved = travel(ours[s][a:b]) * mpu
                    if moved > STILL_SLIDE_M:
                        problems.append(f"{s} foot still in the mocap on frames {run.syn.frames[a]:g}-"
                                        f"{run.syn.frames[b - 1]:g} moves {moved * 100:.1f} cm")
    assert not problems, "; ".join(problems)


# ----------------------------------------------------------------------------------------------------
# Smoothness: no velocity spike at the blend seams


def _steps(rotation: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """(F-1, J) per-frame rotation change (deg) of the bones ``idx``."""
    return angles_deg(rotation[1:, idx], rotation[:-1, idx])


def _around(run: Run, seconds: float) -> tuple[int, int]:
    """Clip indices [lo, hi] of the window widened by ``seconds`` each side."""
    n = int(round(seconds * run.fps))
    return max(run.sel[0] - n, 0), min(run.sel[-1] + n, len(run.clip.frames) - 1)


def spike_bound(mocap_max: float, fps: float) -> float:
    """The largest per-frame change allowed (deg), given the mocap's own (see SPIKE_FACTOR)."""
    return max(SPIKE_FACTOR * mocap_max, mocap_max + SPIKE_DEG_S / fps)


@pytest.mark.parametrize(("case", "fps"),
                         grid())
def test_largest_joint_rotation_change_is_comparable_to_the_mocaps(runs, case, fps):
    run = runs(case, fps)
    names, idx = mapped_bones(run.clip.model)
    lo, hi = _around(run, 0.25)
    s0, s1 = run.sel[0] - 1, run.sel[-1] + 1          # the steps into and out of the window too
    ours = _steps(run.full_rotation[s0:s1 + 1], idx)
    theirs = _steps(run.clip.pose.rotation[lo:hi + 1], idx)
    bound = spike_bound(float(theirs.max()), run.fps)
    f, j = np.unravel_index(np.argmax(ours), ours.shape)
    assert ours.max() <= bound, (
        f"{names[j]} turns {ours[f, j]:.1f} deg between frames {run.clip.frames[s0 + f]:g} and "
        f"{run.clip.frames[s0 + f + 1]:g} ({ours[f, j] * run.fps:.0f} deg/s); the mocap's largest change "
        f"near the window is {theirs.max():.1f} deg (bound {bound:.1f})")


def _seams(run: Run) -> dict[str, int]:
    """Clip indices of the seam frames: recognition, startle key, sustained key, hold end, return."""
    t, frames = run.timing, run.syn.frames
    out = {"recognize": run.sel[0], "sustain": run.sel[run.index(run.syn.key_frames["sustained"])],
           "hold_end": run.sel[int(np.flatnonzero(frames >= t.hold_end - 1e-6)[0])], "return": run.sel[-1]}
    if "startle" in run.syn.key_frames:
        out["startle"] = run.sel[run.index(run.syn.key_frames["startle"])]
    return out


@pytest.mark.parametrize(("case", "fps"), grid())
def test_no_velocity_jump_at_the_blend_seams(runs, case, fps):
    """At each seam the change into and out of the seam frame is not larger than one frame either side."""
    run = runs(case, fps)
    names, idx = mapped_bones(run.clip.model)
    slack = SEAM_DEG_30 * 30.0 / run.fps
    steps = _steps(run.full_rotation, idx)        # steps[i]: clip index i -> i + 1
    moc = _steps(run.clip.pose.rotation, idx)
    problems = []
    for name, s in _seams(run).items():
        at = np.maximum(steps[s - 1], steps[s])
        beside = np.maximum(steps[s - 2], steps[s + 1])
        own = np.maximum(np.maximum(moc[s - 1], moc[s]) - np.maximum(moc[s - 2], moc[s + 1]), 0.0)
        jump = at - beside - own
        j = int(np.argmax(jump))
        if jump[j] > slack:
            problems.append(f"{name} frame {run.clip.frames[s]:g}: {names[j]} turns {at[j]:.1f} deg on the "
                            f"seam, {beside[j]:.1f} one frame either side (mocap's own excess {own[j]:.1f})")
    assert not problems, "; ".join(problems)


# ----------------------------------------------------------------------------------------------------
# Hands (Section V-A-1)


@pytest.mark.parametrize(("case", "fps"), grid())
def test_hands_move_on_straight_lines_within_each_blend_segment(runs, case, fps):
    run = runs(case, fps)
    model, mpu, frames = run.clip.model, run.mpu, run.syn.frames
    problems = []
    for s in ("l", "r"):
        wrist = run.world[:, model.skeleton.index(model.role_map[f"wrist_{s}"][0]), :3, 3]
        shoulder = run.world[:, model.skeleton.index(model.role_map[f"shoulder_{s}"][0]), :3, 3]
        reach = np.linalg.norm(wrist - shoulder, axis=1).max()
        if s in run.syn.blended_hands:
            # The hand took the blended arm's way: a straight line between its keys, paced evenly, would
            # have whipped the shoulder-wrist axis round (past 250 deg/s) in some segment of the approach.
            fastest = max(_line_axis_speed(wrist, shoulder, frames, a, b, run.fps)
                          for name, a, b in segments(run)[:-2])
            if fastest <= 250.0:
                problems.append(f"{s} hand off its lines though they turn the arm at {fastest:.0f} deg/s")
            continue
        for name, a, b in segments(run):
            ii = np.flatnonzero((frames >= a - 1e-6) & (frames <= b + 1e-6))
            if len(ii) < 3 or name.startswith("hold_end"):
                continue        # the return (V-B) is the blended arm's way back to the mocap, not a line
            p0, p1 = wrist[ii[0]], wrist[ii[-1]]
            u = p1 - p0
            length = float(np.linalg.norm(u))
            # A line passing within half an arm of the shoulder bends round it (issue 11: straight, the
            # shoulder-wrist axis sweeps round as the hand goes by): only the others are straight.
            rel = shoulder[ii] - p0
            tt = np.clip(rel @ u / max(length ** 2, 1e-30), 0.0, 1.0)
            if np.linalg.norm(rel - tt[:, None] * u, axis=1).min() < 0.5 * reach:
                continue
            tt = np.clip((wrist[ii] - p0) @ u / max(length ** 2, 1e-30), 0.0, 1.0)
            dev = np.linalg.norm(wrist[ii] - (p0 + tt[:, None] * u), axis=1) * mpu
            if dev.max() > LINE_M:
                problems.append(f"{s} wrist {name}: {dev.max() * 100:.1f} cm off the "
                                f"{length * mpu * 100:.0f} cm line on frame {frames[ii[np.argmax(dev)]]:g}")
    assert not problems, "; ".join(problems)


def _line_axis_speed(wrist: np.ndarray, shoulder: np.ndarray, frames: np.ndarray, a: float, b: float,
                     fps: float) -> float:
    """The fastest turn (deg/s) of the shoulder-wrist axis if the wrist went straight, at an eased pace
    (smoothstep), from its position at frame ``a`` to ``b`` while the shoulder moves as it does."""
    ii = np.flatnonzero((frames >= a - 1e-6) & (frames <= b + 1e-6))
    if len(ii) < 3:
        return 0.0
    x = (frames[ii] - frames[ii[0]]) / (frames[ii[-1]] - frames[ii[0]])
    pace = x * x * (3.0 - 2.0 * x)
    line = wrist[ii[0]] + pace[:, None] * (wrist[ii[-1]] - wrist[ii[0]])
    axis = line - shoulder[ii]
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    cos = np.clip(np.sum(axis[1:] * axis[:-1], axis=1), -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)).max() * fps)


# ----------------------------------------------------------------------------------------------------
# Frame-rate independence


@pytest.mark.parametrize("case", params([((c,), c.id) for c in CASES]))
def test_same_threat_at_24_and_120_fps_gives_the_same_motion_in_seconds(runs, case):
    lo, hi = runs(case, 24), runs(case, 120)
    # The same instant: e.g. frame 20 at 24 fps and frame 96 at 120 fps are 0.7917 s into the CMU clip.
    t_lo = (impact_frame(lo.clip, case) - 1) / lo.fps
    assert t_lo == pytest.approx((impact_frame(hi.clip, case) - 1) / hi.fps, abs=1e-4)
    for a, b, what in ((lo.timing.recognize, hi.timing.recognize, "recognition"),
                       (lo.syn.key_frames["sustained"], hi.syn.key_frames["sustained"], "sustained key"),
                       (lo.timing.hold_end, hi.timing.hold_end, "hold end"),
                       (lo.syn.frames[-1], hi.syn.frames[-1], "return")):
        ta, tb = (a - 1) / lo.fps, (b - 1) / hi.fps
        assert abs(ta - tb) <= 1.0 / 24 + 1e-6, f"{what}: {ta:.4f} s at 24 fps, {tb:.4f} s at 120 fps"
    if case.startle:
        ta = (lo.syn.key_frames["startle"] - 1) / lo.fps
        tb = (hi.syn.key_frames["startle"] - 1) / hi.fps
        assert abs(ta - tb) <= 1.0 / 24 + 1e-6
    names, idx = mapped_bones(hi.clip.model)
    err = angles_deg(lo.poses.sustained.pose.rotation[0, idx], hi.poses.sustained.pose.rotation[0, idx])
    j = int(np.argmax(err))
    assert err.max() <= 2.0, f"sustained pose: {names[j]} differs by {err[j]:.2f} deg between 24 and 120 fps"
    pa = lo.poses.sustained.points
    pb = hi.poses.sustained.points
    for key in ("head", "wrist_l", "wrist_r", "pelvis"):
        if key in pa and key in pb:
            d = np.linalg.norm(np.asarray(pa[key]) - np.asarray(pb[key])) * hi.mpu
            assert d <= 0.01, f"sustained {key} {d * 100:.1f} cm apart between 24 and 120 fps"


@pytest.mark.parametrize("case", params([((c,), c.id) for c in CASES]))
def test_peak_joint_speeds_converge_with_the_frame_rate(runs, case):
    """The same threat at 24, 60 and 120 fps: each bone's peak angular speed (deg/s) agrees (no spike)."""
    hi = runs(case, 120)
    names, idx = mapped_bones(hi.clip.model)

    def peak(run: Run) -> np.ndarray:
        s0, s1 = run.sel[0] - 1, run.sel[-1] + 1
        return _steps(run.full_rotation[s0:s1 + 1], idx).max(axis=0) * run.fps

    fast = peak(hi)
    for fps, factor in ((24, FPS_SPEED_FACTOR), (60, FPS_SPEED_FACTOR_60)):
        slow = peak(runs(case, fps))
        excess = fast - (factor * slow + FPS_SPEED_SLACK_DEG_S)
        j = int(np.argmax(excess))
        assert excess[j] <= 0, (f"{names[j]} peaks at {fast[j]:.0f} deg/s at 120 fps but {slow[j]:.0f} deg/s "
                                f"at {fps} fps")


def test_bone_matrices_are_made_their_nearest_rotation():
    """Bone matrices read from Blender (float32: columns orthogonal to ~1e-7) are made rotations by their
    polar factor, the SVD's (Newton-Schulz steps, not the SVD, for the nearly orthogonal ones)."""
    from scipy.linalg import polar
    from scipy.spatial.transform import Rotation

    from anticipation_addon.core.vec import nearest_rotations as made_rotations

    def nearest_rotations(ms):
        return np.array([polar(x)[0] for x in ms])

    rng = np.random.default_rng(7)
    rot = Rotation.random(300, random_state=7).as_matrix().reshape(100, 3, 3, 3)
    for noise, scale in ((0.0, 1.0), (4e-7, 1.0), (1e-5, 2.5), (1e-2, 1.0)):
        m = scale * rot + noise * rng.normal(size=rot.shape)
        got = made_rotations(m)
        np.testing.assert_allclose(got, nearest_rotations(m.reshape(-1, 3, 3)).reshape(m.shape), atol=1e-12)
        eye = np.broadcast_to(np.eye(3), m.shape)
        np.testing.assert_allclose(np.swapaxes(got, -1, -2) @ got, eye, atol=1e-12)
