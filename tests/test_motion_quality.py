"""Issue 11's sweep: motion quality on frames across every clip, at every frame rate.

Every case of ``tools/sweep.py``: a frontal head threat every 0.5 s of each of the seven clips wherever
its lead time fits, its azimuth (-60..60 deg), speed, size and TTC drawn from the sweep's seed, the cases
given 120, 60, 30 and 24 fps in turn (235 bakes, about two minutes).  Each bake is measured by the
``check`` instrument (``adapters/check.py``: Blender's own evaluation of the baked action against the
capture, with its own role lookup and body model), never by the synthesis's numbers.  The counts per
bound are printed (``-s``).  A bake that refuses must say why in one line.
"""

from __future__ import annotations

import re

import pytest

bpy = pytest.importorskip("bpy")

from conftest import CLIPS, ensure_registered, sweep_tool  # noqa: E402

#: Bounds that hold on every bake of the sweep (issue 11's, as the instrument states them): the return's
#: seams, position and angular (on the bakes whose return ends inside the clip), and the first body
#: part along the ball's path (the block).
HOLD_EVERYWHERE = ("seam_return_position", "seam_return_angular", "first_contact")
#: Bounds not yet met on every bake (issue 11 is open for them): at most this many of the sweep's 235
#: bakes may violate each: the most either Blender version gave (5.0 / 4.2 in the comments when they
#: differ).  The recognition's and the startle's seams fail on one to three bakes each (CMU 131 at 30
#: and 60 fps, the Eyes, JAPAN fighters at 24 and 120 fps).
AT_MOST = {
    "bone_speed": 38,      # 38 / 37
    "pelvis_speed": 69,
    "seam_recognize_position": 1,
    "seam_recognize_angular": 3,
    "seam_startle_position": 2,
    "seam_startle_angular": 1,
    "seam_sustain_position": 39,
    "seam_sustain_angular": 12,     # 12 / 11
    "return_monotonic": 37,
    "return_foot_speed": 39,
    # Feet and balance (Sections III-B, IV), measured with the instrument's capture floor (where the
    # capture rests each foot, at whatever height) and toe tips.  The floor that sees resting feet at
    # any height also sees more of them planted: planted slide counted 87 where it counted 77 (81 with
    # the look-ahead feet's steps).
    "foot_height_sustain": 55,
    "foot_height_impact": 56,
    "planted_lift": 73,
    "planted_slide": 81,
    "balance_sustain_de_leva": 26,   # 26 / 25
    "balance_impact_de_leva": 27,    # 27 / 26
    "balance_sustain_dempster": 29,
    "balance_impact_dempster": 31,
}


@pytest.fixture(scope="module")
def swept():
    """Every case of ``tools/sweep.py`` (a threat every 0.5 s of each clip, the rates in turn), baked
    and measured, with the sweep's summary."""
    ensure_registered()
    sweep, clips = sweep_tool()
    selected = sweep.assign_rates(sweep.cases(clips))
    meta = sweep.run(selected, log=lambda *a, **k: None)
    summary = sweep.summary(selected, meta)
    print()
    sweep.print_summary(summary)
    return selected, summary


def _figures(selected: list[dict], name: str) -> list[tuple[dict, dict]]:
    """(case, figure) of every baked case for a figure name, both sides for the per-foot ones."""
    out = []
    for c in selected:
        if c.get("status") != "baked":
            continue
        for k, f in c["figures"].items():
            if (k == name or re.fullmatch(rf"{name}_(l|r)", k)) and f["pass"] is not None:
                out.append((c, f))
    return out


def test_the_sample_covers_every_clip_at_every_rate(swept):
    selected, summary = swept
    assert {c["clip"] for c in selected} == set(CLIPS)
    for name in CLIPS:
        assert {c["fps"] for c in selected if c["clip"] == name} == {120, 60, 30, 24}, name
    assert summary["resampled"], "a clip was not resampled to its scene's rate"
    refused = sum(summary["refused"].values())
    assert summary["baked"] + summary["skipped_lead_time"] + refused == len(selected)
    assert refused <= 2 and summary["baked"] >= 0.95 * len(selected), summary


def test_a_refused_bake_says_why_in_one_line(swept):
    selected, _ = swept
    for c in selected:
        if c.get("status") == "refused":
            reason = c["reason"]
            assert reason and "\n" not in reason and "Traceback" not in reason, reason


@pytest.mark.parametrize("name", HOLD_EVERYWHERE)
def test_bound_holds_on_every_bake(swept, name):
    selected, _ = swept
    figs = _figures(selected, name)
    assert figs, f"no bake measured {name}"
    bad = [(c["clip"], c["fps"], c["frame"], f["value"], f["bound"]) for c, f in figs if not f["pass"]]
    print(f"{name}: {len(figs) - len(bad)} of {len(figs)} hold")
    assert not bad, f"{name} fails on {len(bad)} of {len(figs)}: {bad[:4]}"


@pytest.mark.parametrize("name", sorted(AT_MOST))
def test_bound_fails_on_no_more_bakes_than_now(swept, name):
    selected, _ = swept
    figs = _figures(selected, name)
    assert figs, f"no bake measured {name}"
    cases = {c["index"] for c, f in figs}
    bad = {c["index"] for c, f in figs if not f["pass"]}
    print(f"{name}: {len(bad)} of {len(cases)} bakes violate")
    assert len(bad) <= AT_MOST[name], f"{name}: {len(bad)} of {len(cases)} bakes violate"
