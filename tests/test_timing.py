"""Timing of the anticipation (Section V-B, Fig. 6) on real clips at 24, 30, 60 and 120 fps.

The frame rates and frame ranges are Blender's: the CMU 131 capture (120 Hz) imported by Blender's
BVH importer at its own rate and into scenes at 24, 30 and 60 fps (``use_fps_scale``).  Every phase is
checked in seconds, so the same threat means the same motion in time whatever the scene's rate.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import CLIPS, clip_path, reset_blender

from anticipation_addon.core.threat import TTC_RANGE
from anticipation_addon.core.timing import (
    HOLD_S,
    RETURN_S,
    SLACK_S,
    STARTLE_RANGE_S,
    STARTLE_S,
    TimingError,
    ease,
    timing,
)

CLIP = "cmu_131_01_start_walk_stop_3dsmax"
FPS = (24, 30, 60, 120)
#: Impact 0.79 s into the clip (frame 96 at 120 fps, 20 at 24 fps): the character stands there.
IMPACT_S = 95 / 120


@pytest.fixture(scope="module")
def scenes():
    """fps -> (scene fps, first frame, last frame) of the clip imported by Blender at that rate."""
    import bpy

    path = clip_path(CLIP)
    out = {}
    for fps in FPS:
        reset_blender()
        scene = bpy.context.scene
        if fps == CLIPS[CLIP]["fps"]:
            bpy.ops.import_anim.bvh(filepath=str(path), update_scene_fps=True, update_scene_duration=True)
        else:
            scene.render.fps, scene.render.fps_base = fps, 1.0
            bpy.ops.import_anim.bvh(filepath=str(path), use_fps_scale=True, update_scene_duration=True)
        action = bpy.context.object.animation_data.action
        start, end = action.frame_range
        out[fps] = (scene.render.fps / scene.render.fps_base, float(np.ceil(start - 1e-4)),
                    float(np.floor(end + 1e-4)))
    return out


def test_blender_resamples_the_clip_to_the_same_duration(scenes):
    """The clip lasts 994 frames of 0.008333 s at every scene rate (within a frame)."""
    for fps, (f, first, last) in scenes.items():
        assert f == pytest.approx(fps, rel=1e-4)
        assert (last - first) / f == pytest.approx(993 * 0.008333, abs=1.0 / f)


@pytest.mark.parametrize("startle", [True, False])
@pytest.mark.parametrize("ttc", [0.4, 0.45, 0.5, 0.55, 0.6])
@pytest.mark.parametrize("fps", FPS)
def test_every_phase_is_at_the_same_time_in_seconds(scenes, fps, ttc, startle):
    f, first, last = scenes[fps]
    impact = float(np.floor(first + IMPACT_S * f + 0.5))
    t = timing(impact, f, ttc, startle=startle, first_frame=first, last_frame=last)
    assert t.fps == f
    assert t.impact == impact
    # Recognition TTC before the impact (Section V-B).
    assert (t.impact - t.recognize) / f == pytest.approx(ttc, abs=0.5 / f)
    # The startle 130-180 ms after recognition (Cooke et al.).
    if startle:
        delay = (t.startle - t.recognize) / f
        assert STARTLE_RANGE_S[0] <= delay <= STARTLE_RANGE_S[1]
        assert delay == pytest.approx(STARTLE_S, abs=1e-9)
    else:
        assert t.startle is None
    # "Just in time": the sustained pose the slack before the impact.
    assert (t.impact - t.sustain) / f == pytest.approx(SLACK_S, abs=1e-9)
    assert t.recognize < (t.startle if startle else t.recognize + 1e-9) < t.sustain < t.impact
    # Nothing collides: hold about a third of a second, then back to the mocap.
    assert (t.hold_end - t.impact) / f == pytest.approx(HOLD_S, abs=1e-9)
    assert (t.ret - t.hold_end) / f == pytest.approx(RETURN_S, abs=1e-9)
    # The frames written: the first whole frame at or after recognition to the last one at or before return.
    lo, hi = t.window
    assert isinstance(lo, int) and isinstance(hi, int)
    # The window ends on the first whole frame at or after the return: that frame is back on the mocap.
    assert 0.0 <= lo - t.recognize < 1.0 and 0.0 <= hi - t.ret < 1.0
    assert first <= lo and hi <= last
    d = t.as_dict()
    assert set(d) == {"recognize", "startle", "sustain", "impact", "hold_end", "ret", "fps"}


@pytest.mark.parametrize("fps", FPS)
def test_the_same_threat_at_any_rate_gives_the_same_seconds(scenes, fps):
    """Against 120 fps: every phase within a frame of the slower rate."""
    ref_f, ref_first, ref_last = scenes[120]
    f, first, last = scenes[fps]
    ref = timing(float(np.floor(ref_first + IMPACT_S * ref_f + 0.5)), ref_f, 0.5, first_frame=ref_first,
                 last_frame=ref_last)
    t = timing(float(np.floor(first + IMPACT_S * f + 0.5)), f, 0.5, first_frame=first, last_frame=last)
    for name in ("recognize", "startle", "sustain", "impact", "hold_end", "ret"):
        a = (getattr(t, name) - first) / f
        b = (getattr(ref, name) - ref_first) / ref_f
        assert a == pytest.approx(b, abs=1.0 / f), name
    lo, hi = t.window
    rlo, rhi = ref.window
    assert (lo - first) / f == pytest.approx((rlo - ref_first) / ref_f, abs=1.0 / f)
    assert (hi - first) / f == pytest.approx((rhi - ref_first) / ref_f, abs=1.0 / f)




@pytest.mark.parametrize(("ttc", "fps"), [
    pytest.param(t, f, id=f"{t}-{f}")
    for t in (0.4, 0.5, 0.6) for f in FPS])
def test_impact_too_close_to_the_clip_start_says_how_much_time_there_is(scenes, fps, ttc):
    f, first, last = scenes[fps]
    have_s = 0.3
    impact = first + round(have_s * f)
    with pytest.raises(TimingError) as err:
        timing(impact, f, ttc, first_frame=first, last_frame=last)
    msg = str(err.value)
    m = re.search(r"only (\d+\.\d+) s", msg)
    assert m, msg
    assert float(m.group(1)) == pytest.approx((impact - first) / f, abs=5e-4)
    assert f"{ttc:.3f} s" in msg, msg            # the TTC it needs
    m = re.search(r"at least (\d+\.\d+) frames later", msg)
    assert m, msg
    needed = float(m.group(1))
    assert needed == pytest.approx(ttc * f - (impact - first), abs=0.05)
    # Moving the impact that much later (rounded up to a whole frame) is enough.
    t = timing(impact + np.ceil(needed - 1e-6), f, ttc, first_frame=first, last_frame=last)
    assert t.recognize >= first - 0.01  # timing() allows a hundredth of a frame (fps read as 120.0048)


@pytest.mark.parametrize("fps", FPS)
def test_recognition_on_the_first_frame_is_allowed(scenes, fps):
    f, first, last = scenes[fps]
    impact = first + 0.5 * f
    t = timing(impact, f, 0.5, first_frame=first, last_frame=last)
    assert t.recognize == pytest.approx(first, abs=1e-6)
    assert t.window[0] == first


@pytest.mark.parametrize("fps", FPS)
def test_the_window_ends_with_the_clip_when_the_return_does_not_fit(scenes, fps):
    """A clip that ends before the return keeps the phases' times (a return squeezed into the frames
    left would whip): the window stops at the clip's last frame, part of the way back."""
    f, first, last = scenes[fps]
    impact = last - round(0.4 * f)          # 0.4 s before the end: the hold fits, the return does not
    t = timing(impact, f, 0.5, first_frame=first, last_frame=last)
    assert t.ret == timing(impact, f, 0.5).ret and t.ret > last      # the return's pace, unclipped
    assert t.hold_end == pytest.approx(impact + HOLD_S * f)
    assert t.window[1] == last and t.end == last and t.as_dict()["end"] == last
    impact = last - round(0.2 * f)          # not even the hold fits
    t = timing(impact, f, 0.5, first_frame=first, last_frame=last)
    assert t.hold_end > last and t.window[1] == last
    t = timing(last - round(0.8 * f), f, 0.5, first_frame=first, last_frame=last)   # it fits: no end
    assert t.end is None and "end" not in t.as_dict() and t.window[1] <= last


@pytest.mark.parametrize(("ttc", "used"),
                         [(0.1, TTC_RANGE[0]), (0.25, 0.25), (1.0, 1.0), (3.0, TTC_RANGE[1])])
def test_ttc_is_kept_in_the_papers_range(scenes, ttc, used):
    f, first, last = scenes[120]
    t = timing(900.0, f, ttc, first_frame=first, last_frame=last)
    assert (t.impact - t.recognize) / f == pytest.approx(used)


def test_bad_rates_and_startle_times_are_refused():
    with pytest.raises(TimingError, match="frame rate"):
        timing(100, 0.0, 0.5)
    with pytest.raises(TimingError, match="130-180 ms"):
        timing(100, 30.0, 0.5, startle_s=0.2)


def test_ease_has_zero_slope_at_both_ends_and_is_monotone():
    t = np.linspace(0.0, 1.0, 1001)
    w = ease(t)
    assert w[0] == 0.0 and w[-1] == 1.0
    assert np.all(np.diff(w) >= 0)
    h = 1e-4
    assert (ease(np.array([h]))[0] - 0.0) / h < 1e-3
    assert (1.0 - ease(np.array([1 - h]))[0]) / h < 1e-3
    assert ease(np.array([-1.0, 2.0])).tolist() == [0.0, 1.0]
    # Peak slope 1.5 (the rate bounds of test_synthesis rely on it).
    assert np.max(np.diff(w)) / (t[1] - t[0]) == pytest.approx(1.5, abs=1e-3)
