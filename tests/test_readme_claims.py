"""What the README and the paper promise, each measured against an independent reference (the numbers are
typed here from the README or the paper, never imported from the module that implements them).

* The phases in seconds on a real bake's timeline markers at 24, 30, 60 and 120 fps (Section V-B): the
  recognition TTC before the impact, the startle 130-180 ms after it, the sustained pose complete 1/30 s
  before the impact, the pose held a third of a second, then 0.3 s back to the motion.
* "The neck takes back 60% of the trunk's lean so the face stays level": the head's pitch against the
  trunk's, measured on the points of the sustained pose.
* The 10 cm brace (Section IV): the balanced centre of mass, recomputed from the pose with de Leva's
  table, moves 10 cm toward the threat compared with no brace.
* "3-4 evaluations of the pose model for a typical threat": the balance's calls of it, counted.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import import_clip  # noqa: E402

# The README's and the paper's numbers (seconds, metres), typed from the text.
PAPER_STARTLE_S = (0.130, 0.180)
README_SLACK_S = 1.0 / 30.0
PAPER_HOLD_S = 1.0 / 3.0
README_RETURN_S = 0.30
README_GAZE_KEEP = 0.60
PAPER_BRACE_M = 0.10
README_EVALUATIONS = (3, 4)

WALK = "cmu_02_01_walk"
FIGHT = "eyesjapan_fighting-31-syotei-yokoyama"


@pytest.mark.parametrize("fps", [24, 30, 60, 120])
def test_the_baked_markers_are_the_papers_phase_times_in_seconds(addon, fps):
    from anticipation_addon.adapters.bake import bake_threat, create_threat

    arm = import_clip(WALK)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = fps, 1.0
    ttc = 0.5
    impact = 1 + round(1.5 * fps)
    thr = create_threat(arm, scene, frame=impact, ttc=ttc, startle=True, name="ball")
    bake_threat(thr, scene)
    marks = {m.name.split(":", 1)[1]: m.frame for m in scene.timeline_markers if m.name.startswith("ball:")}
    sec = {k: (v - impact) / fps for k, v in marks.items()}
    half = 0.5 / fps + 1e-9           # markers sit on whole frames
    assert marks["impact"] == impact
    assert sec["recognize"] == pytest.approx(-ttc, abs=half)
    assert PAPER_STARTLE_S[0] - half <= sec["startle"] - sec["recognize"] <= PAPER_STARTLE_S[1] + half
    assert sec["sustain"] == pytest.approx(-README_SLACK_S, abs=half)
    assert sec["return"] == pytest.approx(PAPER_HOLD_S + README_RETURN_S, abs=1.0 / fps + 1e-9)


def _sustained(clip_name: str, frame: float, brace: float, size: float = 0.0, speed: float = 30.0,
               az: float = 0.0, ttc: float = 0.5):
    from test_rules import clip_data, make_threat

    from anticipation_addon.core import anticipation as ant

    key = (clip_name,)
    if key not in _CLIP:
        _CLIP[key] = clip_data(clip_name)
    c = _CLIP[key]
    if frame < 1.0:                   # a fraction of the clip
        frame = int(c.frames[0] + frame * (len(c.frames) - 1))
    t = make_threat(c, int(frame), az, 0.0, size, speed, brace=brace, ttc=ttc)
    return c, t, ant.anticipate(c.model, c.pose, c.world, c.fps, t, c.planted, c.ground)


_CLIP: dict = {}


def _points(c, channels) -> dict[str, np.ndarray]:
    from anticipation_addon.core.fk import world_matrices

    return {k: v[0] for k, v in c.model.points(world_matrices(c.model.skeleton, channels)).items()}


def _pitch(v: np.ndarray, facing: np.ndarray) -> float:
    """Forward tilt of ``v`` from vertical, degrees, in the plane of ``facing`` and up."""
    f = np.array([facing[0], facing[1], 0.0]) / np.linalg.norm(facing[:2])
    return math.degrees(math.atan2(float(v @ f), float(v[2])))


@pytest.mark.parametrize("frame", [60, 120])
def test_the_neck_takes_back_sixty_percent_of_the_trunks_lean(addon, frame):
    """A fast small threat from the front: the trunk leans back, the head tilts back only 40% as far."""
    from test_rules import character_axes

    c, _t, res = _sustained(FIGHT, frame, brace=0.0)
    facing, _ = character_axes(c.model, c.world[res.impact_index])
    before, after = _points(c, res.origination), _points(c, res.sustained.rules_pose)
    # the trunk's lean is what pelvis, waist and back add up to: the tilt of its top segment (back to neck)
    trunk = [_pitch(p["neck"] - p["back"], facing) for p in (before, after)]
    head = [_pitch(p["head_top"] - p["neck"], facing) for p in (before, after)]
    lean, tilt = trunk[1] - trunk[0], head[1] - head[0]
    assert lean < -20.0, lean                       # leaning well back, away from the threat
    kept = 1.0 - tilt / lean
    assert kept == pytest.approx(README_GAZE_KEEP, abs=0.1), (lean, tilt)


def _brace_shift(az: float, ttc: float) -> tuple[float, dict]:
    """(m) how far the paper's brace moves the sustained pose's COM toward the threat (the same threat
    with and without it; de Leva's COM, not the module's), and the braced pose's report."""
    from anticipation_addon.core import body

    coms, rep = {}, {}
    for brace in (0.0, PAPER_BRACE_M):
        c, t, res = _sustained(FIGHT, 90, brace=brace, size=0.5, speed=25.0, az=az, ttc=ttc)
        p = _points(c, res.sustained.pose)
        coms[brace] = body.whole_body_com(p, c.model.total_mass, c.model.sex)
        rep = res.sustained.report(c.model.metres_per_unit)
    toward = -np.array([t.direction[0], t.direction[1], 0.0])
    toward /= np.linalg.norm(toward)
    return float(np.squeeze((coms[PAPER_BRACE_M] - coms[0.0]) @ toward)) * c.model.metres_per_unit, rep


@pytest.mark.parametrize("az", [0.0, 60.0])
def test_the_brace_moves_the_centre_of_mass_ten_centimetres_toward_the_threat(addon, az):
    """Where the threat leaves the time (a TTC of 1 s, the long end of the paper's range)."""
    shift_m, _rep = _brace_shift(az, ttc=1.0)
    assert shift_m == pytest.approx(PAPER_BRACE_M, abs=0.03)


def test_a_short_ttc_gives_a_smaller_brace_and_says_so(addon):
    """With 0.3 s the hips cannot get the whole way within issue 11's pelvis speed: the brace gives way,
    and the report says the budget held the pelvis."""
    short, rep = _brace_shift(0.0, ttc=0.3)
    long, _ = _brace_shift(0.0, ttc=1.0)
    assert short < long - 0.02 and rep["pelvis_budget_binding"] is True
    assert rep["pelvis_budget_m"] < 0.1


def test_the_balance_takes_three_to_four_evaluations_of_the_pose_model(addon, monkeypatch):
    """The median over typical threats: a volleyball at 25 m/s from the front and both sides, on three
    frames of two real clips."""
    from anticipation_addon.core import anticipation as ant

    counts: list[int] = []
    real = ant.balance

    def counting(evaluate, x0, *args, **kw):
        n = [0]

        def wrapped(xs):
            n[0] += 1
            return evaluate(xs)

        out = real(wrapped, x0, *args, **kw)
        counts.append(n[0])
        return out

    monkeypatch.setattr(ant, "balance", counting)
    for clip in (WALK, FIGHT):
        for frac in (0.3, 0.5, 0.7):
            for az in (0.0, 35.0, -50.0):
                _sustained(clip, frac, brace=PAPER_BRACE_M, size=0.27, speed=25.0, az=az)
    assert len(counts) == 18
    assert README_EVALUATIONS[0] <= float(np.median(counts)) <= README_EVALUATIONS[1], counts
