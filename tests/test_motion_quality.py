"""Issue 11's sweep, sampled: motion quality on frames picked across every clip, at every frame rate.

A fixed subset of ``tools/sweep.py``'s cases (its threats every 0.5 s of each of the seven clips, drawn
from its seed): :data:`PER_CLIP` cases spread evenly over each clip, given the four rates in turn so
that every clip is baked at 120, 60, 30 and 24 fps.  Each bake is measured by the ``check`` instrument
(``adapters/check.py``: Blender's own evaluation of the baked action against the capture, with its own
role lookup and body model), never by the synthesis's numbers.  The counts per bound are printed
(``-s``).  A bake that refuses must say why in one line.
"""

from __future__ import annotations

import re
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import CLIPS, MOCAP_DIR, ROOT, ensure_registered  # noqa: E402

#: Cases per clip (7 clips x 4 = 28 bakes: about a minute and a half on this machine).
PER_CLIP = 4

#: Bounds that hold on every bake of the sample (issue 11's, as the instrument states them): the
#: seams at the recognition and at the startle key, the return's angular seam, and the first body part
#: along the ball's path.
HOLD_EVERYWHERE = ("seam_recognize_position", "seam_recognize_angular", "seam_startle_position",
                   "seam_startle_angular", "seam_return_angular", "first_contact")
#: Bounds not yet met on every bake (issue 11 is open for them): at most this many of the sample's 28
#: bakes may violate each.  In the comments, the same sample measured on the synthesis before issue
#: 11's seam, balance-shift and return fixes.
AT_MOST = {
    "bone_speed": 10,               # was 24, then 15 (before the hands' blended-arm way, V-A-1)
    "pelvis_speed": 24,             # was 26
    "seam_sustain_position": 7,     # was 9
    "seam_sustain_angular": 3,      # was 4
    "seam_return_position": 2,      # was 6
    "return_monotonic": 4,          # was 12
    "return_foot_speed": 7,         # was 7
    # Feet and balance (Sections III-B, IV), measured with the instrument's capture floor and toe tips;
    # "was": the key poses and feet before the III-B origination and the planted feet's pinning.
    "foot_height_sustain": 12,      # was 19
    "foot_height_impact": 11,       # was 18
    "planted_lift": 7,              # was 10
    "planted_slide": 8,             # was 20
    "balance_sustain_de_leva": 4,   # was 4
    "balance_impact_de_leva": 3,    # was 3
    "balance_sustain_dempster": 4,  # was 4
    "balance_impact_dempster": 2,   # was 3
}


def _sample() -> list[dict]:
    sys.path.insert(0, str(ROOT / "tools"))
    import sweep

    clips = sorted(MOCAP_DIR.glob("*.bvh"))
    if {p.stem for p in clips} < set(CLIPS):
        pytest.skip(f"the seven real clips are not all in {MOCAP_DIR}")
    every = sweep.cases(clips)
    picked = []
    for name in sorted(CLIPS):
        own = [c for c in every if c["clip"] == name and c["time_s"] >= c["ttc"] + 0.05]
        picked += [own[int(i)] for i in np.linspace(0, len(own) - 1, PER_CLIP).round()]
    return sweep.assign_rates(picked)


@pytest.fixture(scope="module")
def swept():
    ensure_registered()
    sys.path.insert(0, str(ROOT / "tools"))
    import sweep

    selected = _sample()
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
    assert summary["baked"] >= len(selected) - 4, f"only {summary['baked']} of {len(selected)} baked"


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
