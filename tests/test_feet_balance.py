"""Issue 11's feet and balance (Sections III-B and IV) on frames picked at random across the clips.

Three layers, each against an independent reference:

* the ``check`` instrument's own floor and feet (``core/quality.py``, Blender's evaluation of the
  capture): the capture measured against itself stands on its floor where its feet are still, on every
  clip (the floor is the capture's; a foot's lowest point includes its toes);
* the key poses (``core/anticipation.py``) on single-support frames of the walks: the free foot put
  down as the mocap plants it (read from the clip on that frame), the planted foot neither risen nor
  slid (against the mocap at the impact), both feet on the floor under them, the brace kept;
* bakes of random sweep cases (``tools/sweep.py``'s seed, every clip, the four rates) measured by the
  instrument: the feet at the sustain key and the impact, planted feet over the window and the COM
  margin by de Leva's and Dempster's tables, against the capture's own.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_rules import clip_data, make_threat, solve

from anticipation_addon.core import anticipation as ant
from anticipation_addon.core import quality
from anticipation_addon.core.contact import foot_floors
from anticipation_addon.core.fk import world_matrices

bpy = pytest.importorskip("bpy")

from conftest import CLIPS, ensure_registered, import_clip, sweep_tool  # noqa: E402

WALKS = ("cmu_02_01_walk", "cmu_131_01_start_walk_stop_3dsmax")
#: The issue's tolerance for a foot on the floor, a planted foot's rise and slide (m).
TOL_M = 0.01
RNG = np.random.default_rng(1111)


def _capture_floors(name: str):
    """The clip imported, the instrument's reading of it and the floor under each foot: (armature,
    scene, capture, fps, metres per unit, side -> (F,) floor m)."""
    from anticipation_addon.adapters import bake, check

    arm = import_clip(name)
    scene = bpy.context.scene
    source, slot, _ = bake.source_of(arm)
    cap = check.Capture(arm, source, slot, scene)
    fps = scene.render.fps / scene.render.fps_base
    mpu = cap.metres_per_unit
    return arm, scene, cap, fps, mpu, quality.foot_floors(cap.motion, cap.body, fps, mpu)


# ---------------------------------------------------------------------------------------------------
# The instrument: the capture stands on its own floor
# ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", sorted(CLIPS))
def test_the_capture_stands_on_its_own_floor(addon, name):
    """Where the capture's foot is still (its centre under 5 cm/s) and low, or stands still for a quarter
    of a second or more at whatever height, the instrument reads it on the floor: its lowest point
    within 1 cm of the floor under it on at least 95% of up to 20 random frames of each kind and foot.
    (With the floor taken as the 5th percentile of each foot's lowest point over the clip, the CMU
    walk's standing feet read 3 cm up, CMU 131's 6 cm; with the still frames limited to the lower half
    of the clip's heights, the Eyes, JAPAN fighter's standing feet read 2-4 cm up, CMU 131's last
    second 4-5 cm: the floor is where the capture rests its feet, and those floors are not level.)"""
    _arm, _scene, cap, fps, mpu, floors = _capture_floors(name)
    heights = []
    for s in quality.SIDES:
        pts = cap.motion.points[:, cap.body.feet[s]] * mpu
        low = pts[..., 2].min(1)
        speed = np.linalg.norm(np.gradient(pts.mean(1), axis=0), axis=-1) * fps
        slow = speed < 0.05
        edges = np.flatnonzero(np.diff(np.concatenate([[0], slow.astype(np.int8), [0]])))
        standing = [np.arange(a, b) for a, b in zip(edges[::2], edges[1::2], strict=True)
                    if b - a >= 0.25 * fps]
        for still in (np.flatnonzero(slow & (low <= np.median(low))),
                      np.concatenate(standing) if standing else np.array([], int)):
            if len(still) < 10:
                continue
            pick = RNG.choice(still, size=min(20, len(still)), replace=False)
            heights += list(low[pick] - floors[s][pick])
    assert len(heights) >= 20, f"{name}: too few still frames"
    on = np.abs(np.array(heights)) <= TOL_M
    assert on.mean() >= 0.95, (name, np.round(np.array(heights)[~on] * 100, 1))


def test_a_foot_rolling_onto_its_toes_keeps_its_toes_on_the_floor(addon):
    """Mocap feet mostly end at the ball: the instrument's foot has a toe tip, so the Eyes, JAPAN
    fighter's foot with its heel raised 2-5 cm on frames the clip's own analysis has it planted (its
    toes down) reads within 1 cm of the floor on most of them; without the toe tip, on at most half."""
    from anticipation_addon.adapters import analysis

    arm, scene, cap, fps, mpu, floors = _capture_floors("eyesjapan_fighting-01-provocation-takiguchi")
    planted = analysis.analyse(arm, scene).support.planted
    nb = cap.body.n_bones
    with_toe, without = [], []
    for k, s in enumerate(quality.SIDES):
        heel = cap.motion.points[:, 2 * nb + k, 2] * mpu - floors[s]
        idx = cap.body.feet[s]
        rolled = np.flatnonzero((heel > 0.02) & (heel < 0.05) & planted[s][:len(heel)])
        for out, pts in ((with_toe, idx), (without, idx[idx != 2 * nb + 2 + k])):
            out += list(cap.motion.points[rolled][:, pts, 2].min(1) * mpu - floors[s][rolled])
    assert len(with_toe) >= 5, "no frame with a raised heel on a planted foot"
    on = np.mean(np.abs(with_toe) <= TOL_M)
    off = np.mean(np.abs(without) <= TOL_M)
    print(f"raised heels on planted feet: {on:.0%} on the floor with the toe tip, {off:.0%} without")
    assert on >= 0.75 and off <= 0.5, (on, off)


# ---------------------------------------------------------------------------------------------------
# The key poses on single-support frames
# ---------------------------------------------------------------------------------------------------

def single_support_frames(clip, n: int = 3) -> list[int]:
    """``n`` random frames with one foot planted and the other in the air, whose recognition fits after
    the clip's start and whose free foot lands within the next half second."""
    fps = clip.fps
    lead = int(np.ceil(0.8 * fps)) + 2
    out = []
    for i in range(lead, len(clip.frames) - int(fps)):
        pl = {s: bool(clip.planted[s][i]) for s in "lr"}
        if sum(pl.values()) != 1:
            continue
        free = "l" if not pl["l"] else "r"
        if clip.planted[free][i + ant.lookahead_frames(fps):i + int(0.5 * fps)].any():
            out.append(i)
    return sorted(RNG.choice(out, size=min(n, len(out)), replace=False).tolist())


def feet_of(clip, world: np.ndarray) -> dict[str, np.ndarray]:
    """Side -> (K, 3) the contact points of each foot in metres (the clip's own foot geometry)."""
    mpu = clip.model.metres_per_unit
    return {s: p[0] * mpu for s, p in clip.model.foot_points(world[None]).items()}


@pytest.fixture(scope="module", params=WALKS)
def cases(request):
    clip = clip_data(request.param)
    out = []
    for i in single_support_frames(clip):
        frame = int(round(clip.frames[i]))
        res = solve(clip, make_threat(clip, frame, 0.0, 0.0, 0.5, 26.0))
        sus = world_matrices(clip.model.skeleton, res.sustained.pose)[0]
        out.append((clip, i, res, sus))
    assert out, "no single-support frame found"
    return out


def test_both_feet_on_the_floor_at_the_key(cases):
    """Section III-B: in the sustained pose both feet's lowest contact points are within 1 cm of the
    floor under them (where the mocap rests that foot around its source frame), the planted foot's
    within 1 cm of it or of the mocap's own foot on the impact frame (the mocap stands a foot 1-1.5 cm
    below its resting median on some frames: CMU 02_01 frame 124, CMU 131 frame 210)."""
    for clip, i, res, sus in cases:
        mpu = clip.model.metres_per_unit
        floors = foot_floors(clip.model.foot_points(clip.world), clip.planted, clip.ground, res.feet_from,
                             clip.fps)
        feet = feet_of(clip, sus)
        for s in "lr":
            h = feet[s][:, 2].min() - floors[s] * mpu
            own = feet_of(clip, clip.world[i])[s][:, 2].min() - floors[s] * mpu
            assert abs(h) <= TOL_M or (res.planted_at_impact[s] and abs(h - own) <= TOL_M), (
                clip.name, i, s, h, own)


def test_free_foot_lands_as_the_mocap_plants_it(cases):
    """The free foot is put down as the mocap has it on its source frame (Section III-B): its look-ahead
    frame (83 ms) if the mocap has it down or low then, else the frame the mocap plants it next, within
    half a second; each contact point within 1 cm horizontally of the mocap's foot there, and as flat
    (or, where the mocap lands it too late or too far, as flat at its look-ahead position)."""
    for clip, i, res, sus in cases:
        s = next(s for s in "lr" if not res.planted_at_impact[s])
        j = res.feet_from[s]
        assert i + res.lookahead <= j <= i + 0.5 * clip.fps + 1, (clip.name, i, j)
        got, ref = feet_of(clip, sus)[s], feet_of(clip, clip.world[j])[s]
        assert abs(np.ptp(got[:, 2]) - np.ptp(ref[:, 2])) <= 1e-3
        if any("look-ahead position" in n for n in res.notes):
            # landing too late or too far: the sole as the mocap lands it, at the look-ahead position
            look = clip.model.points(clip.world[i + res.lookahead][None])[f"ankle_{s}"][0]
            ankle = clip.model.points(sus[None])[f"ankle_{s}"][0]
            assert np.linalg.norm((ankle - look)[:2]) * clip.model.metres_per_unit <= TOL_M, (clip.name, i)
        else:
            assert np.abs(got[:, :2] - ref[:, :2]).max() <= TOL_M, (clip.name, i, got - ref)


def test_planted_foot_neither_rises_nor_slides(cases):
    """The foot the mocap has planted at the impact stays where the mocap has it: no point higher or
    further (horizontally) than 1 cm from the mocap's at the impact frame, in both key poses."""
    for clip, i, res, sus in cases:
        s = next(s for s in "lr" if res.planted_at_impact[s])
        ref = feet_of(clip, clip.world[i])[s]
        orig = world_matrices(clip.model.skeleton, res.origination)[0]
        for w in (orig, sus):
            got = feet_of(clip, w)[s]
            assert (got[:, 2] - ref[:, 2]).max() <= TOL_M, (clip.name, i)
            assert np.linalg.norm(got[:, :2] - ref[:, :2], axis=1).max() <= TOL_M, (clip.name, i)


def test_the_brace_is_kept_on_single_support_frames(cases):
    """Section IV's brace survives the feet: the sustained pose's COM is shifted toward the threat from
    the look-ahead frame's COM (by at least 5 of the brace's 10 cm, or to the support polygon's edge),
    where the threat leaves the hips the time to get there (a TTC of 1 s: issue 11's pelvis speed)."""
    for clip, i, _res, _sus in cases:
        res = solve(clip, make_threat(clip, int(round(clip.frames[i])), 0.0, 0.0, 0.5, 26.0, ttc=1.0))
        mpu = clip.model.metres_per_unit
        fwd = clip.model.frame(clip.world[i][None])[0][0]
        toward = fwd / np.linalg.norm(fwd[:2])          # the threat comes from straight ahead (az 0)
        ahead = min(i + res.lookahead, len(clip.frames) - 1)
        base = clip.model.com(clip.world[ahead][None])[0]
        shift = float((res.sustained.com_after - base)[:2] @ toward[:2]) * mpu
        des = float((res.sustained.com_des - base)[:2] @ toward[:2]) * mpu
        assert shift >= min(0.05, des - 0.02), (clip.name, i, shift, des)


def test_a_foot_that_does_not_come_down_is_refused_or_put_down():
    """A threat on a frame where a foot is in the air until the clip ends is refused when asked, naming
    the foot; otherwise the foot is put down at its look-ahead position, saying so."""
    clip = clip_data("cmu_02_01_walk")
    n = len(clip.frames)
    planted = {"l": np.ones(n, bool), "r": np.ones(n, bool)}
    planted["r"][n - 10:] = False
    with pytest.raises(ant.AnticipationError, match="right foot is in the air and does not come down"):
        ant.foot_sources(planted, n - 5, n - 1, clip.fps, clip.frames)
    notes: list[str] = []
    src = ant.foot_sources(planted, n - 5, n - 1, clip.fps, clip.frames, strict=False, notes=notes)
    assert src == {"l": n - 5, "r": n - 1}
    assert len(notes) == 1 and "right foot" in notes[0] and "look-ahead position" in notes[0]


def test_both_feet_in_the_air_is_refused_and_a_landing_foot_is_put_where_it_lands():
    """Both feet off the ground at the impact (a jump) is refused when asked; a foot landing a moment
    after the impact is put where it lands."""
    clip = clip_data("cmu_02_01_walk")
    n = len(clip.frames)
    planted = {s: np.ones(n, bool) for s in "lr"}
    for s in "lr":
        planted[s][100:110] = False
    with pytest.raises(ant.AnticipationError, match="both feet are in the air"):
        ant.foot_sources(planted, 105, 106, clip.fps, clip.frames)
    planted["l"][100:110] = True
    assert ant.foot_sources(planted, 105, 106, clip.fps, clip.frames) == {"l": 105, "r": 110}


# ---------------------------------------------------------------------------------------------------
# Bakes measured by the instrument
# ---------------------------------------------------------------------------------------------------

#: Random sweep cases baked (two per rate, over the clips).
BAKES = 8


@pytest.fixture(scope="module")
def baked():
    ensure_registered()
    sweep, clips = sweep_tool()
    every = [c for c in sweep.cases(clips) if c["time_s"] >= c["ttc"] + 0.05]
    rng = np.random.default_rng(2026)
    picked = [every[int(i)] for i in sorted(rng.choice(len(every), size=BAKES, replace=False))]
    selected = sweep.assign_rates(picked)
    sweep.run(selected, log=lambda *a, **k: None)
    return [c for c in selected if c.get("status") == "baked"]


def _share(bakes: list[dict], prefix: str) -> tuple[int, int]:
    figs = [f for c in bakes for k, f in c["figures"].items()
            if k.startswith(prefix) and f["pass"] is not None]
    return sum(bool(f["pass"]) for f in figs), len(figs)


def test_feet_and_balance_at_the_keys_on_random_bakes(baked):
    """On random frames of every clip at every rate, measured by Blender's evaluation: most feet stand
    within 1 cm of the floor at the sustain key and the impact, most planted feet neither rise nor slide
    more than 1 cm over the window, and the COM margin is never worse than the capture's (or inside
    the polygon) by either table on most keys; the ball still meets the arm first on every bake.  (The
    counts over the full sweep are in README's motion-quality section.)"""
    assert len(baked) >= BAKES - 1
    for prefix, share in (("foot_height_", 0.6), ("planted_lift_", 0.6), ("planted_slide_", 0.6),
                          ("balance_", 0.7)):
        ok, n = _share(baked, prefix)
        print(f"{prefix}: {ok} of {n} hold")
        assert n and ok >= share * n, (prefix, ok, n)
    ok, n = _share(baked, "first_contact")
    assert ok == n, "a ball touched something before the arm"


#: Sweep cases (``tools/sweep.py`` index -> the free foot) whose free foot the core puts down at its
#: look-ahead while the capture's is still in the air, the capture landing it 10-30 cm further on within
#: the window: the Eyes, JAPAN provocation at 24 fps, the heel-drop kick at 60 fps, the sneak at 30 fps.
LOOK_AHEAD_CASES = {91: "l", 161: "r", 222: "r"}


@pytest.mark.parametrize("index", sorted(LOOK_AHEAD_CASES))
def test_a_foot_put_down_ahead_steps_to_the_captures_landing(addon, index):
    """Section III-B with V-A: a foot put down at its look-ahead position while the capture's is in the
    air then steps with the capture's swing to where the capture lands it, so over the capture's planted
    frames (the instrument's own reading) it slides no more than 1 cm; standing still until the capture
    landed and then gliding to it, the same foot slid 10-29 cm."""
    sweep, clips = sweep_tool()
    case = next(c for c in sweep.assign_rates(sweep.cases(clips)) if c["index"] == index)
    sweep.run([case], log=lambda *a, **k: None)
    assert case["status"] == "baked", case.get("reason")
    slide = case["figures"][f"planted_slide_{LOOK_AHEAD_CASES[index]}"]
    assert slide["value"] <= TOL_M, slide
