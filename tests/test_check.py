"""The ``check`` instrument (issue 11): each measure against a reference it did not compute itself.

Synthetic actions keyed here with a known angular speed or a known foot slide, the capture checked
against itself, the swept ball test against the analytic time of contact, the support margin against
hand-computed distances, and the issue's own reproduction on the project's main clip.  The CLI runs as a
real subprocess on a baked file.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from conftest import CLIPS, ROOT, ensure_registered, import_clip  # noqa: E402

from anticipation_addon.core import quality  # noqa: E402

WALK = "cmu_02_01_walk"


def _capture(arm):
    from anticipation_addon.adapters import bake, check

    source, slot, _ = bake.source_of(arm)
    return check.Capture(arm, source, slot, bpy.context.scene)


def _fake_result(arm, phases: dict[str, int], edit=None, threat: str = "fake"):
    """A copy of the armature's action marked as a bake result of ``threat``, with the phase markers;
    ``edit(action)`` changes its keys.  Returns the result action."""
    from anticipation_addon.adapters import bake

    source = arm.animation_data.action
    result = source.copy()
    result.name = f"{source.name}.{threat}"
    result[bake.SOURCE] = source.name
    result[bake.SOURCE_SLOT] = ""
    result[bake.RESULT_THREAT] = threat
    result[bake.RESULT_ARMATURE] = arm.name
    for p, f in phases.items():
        bpy.context.scene.timeline_markers.new(f"{threat}:{p}", frame=int(f))
    if edit is not None:
        edit(result)
    return result


def _fcurves(action, arm, path: str):
    from anticipation_addon import compat

    return {fc.array_index: fc for fc in compat.fcurves_of(action, arm) if fc.data_path == path}


# ---------------------------------------------------------------------------------------------------
# Body model and scale
# ---------------------------------------------------------------------------------------------------

def test_role_lookup_finds_both_sides_and_the_scale_on_every_clip(clip_name):
    arm = import_clip(clip_name)
    cap = _capture(arm)
    bm, nb = cap.body, len(cap.names)

    def bone(point: str) -> str:
        return cap.names[bm.joints[point] % nb].lower()

    # The clips' own names say which side a bone is on: the lookup used only geometry.
    for s, words in (("l", ("left", "_l_", "lhip")), ("r", ("right", "_r_", "rhip"))):
        for j in ("hip", "knee", "shoulder", "elbow"):
            assert any(w in bone(f"{j}_{s}") for w in words), (j, s, bone(f"{j}_{s}"))
    # Metres per unit from the 1.75 m default height: near the clip's known file unit (within 15 %; the
    # subjects are not all 1.75 m tall), never 1 unit = 1 m.
    known = CLIPS[clip_name]["m_per_unit"]
    assert abs(cap.metres_per_unit / known - 1) < 0.15, (cap.metres_per_unit, known)


def test_two_segment_tables_agree_on_a_standing_frame():
    arm = import_clip("eyesjapan_fighting-31-syotei-yokoyama")
    cap = _capture(arm)
    pts = quality.body_points(cap.body, cap.motion.points[cap.ref:cap.ref + 1])
    a, b = (quality.com(pts, t)[0] * cap.metres_per_unit for t in quality.TABLES)
    midh = pts["midh"][0] * cap.metres_per_unit
    # de Leva and Dempster put an upright body's COM within 1.5 cm of each other over the ground (what the
    # support margin uses) and within 5 cm in height, a few cm above the hips.
    assert np.linalg.norm((a - b)[:2]) < 0.015 and abs(a[2] - b[2]) < 0.05
    assert 0.0 < a[2] - midh[2] < 0.2 and np.linalg.norm((a - midh)[:2]) < 0.08


# ---------------------------------------------------------------------------------------------------
# Measures against keyed references
# ---------------------------------------------------------------------------------------------------

def test_angular_speed_of_a_bone_keyed_at_a_known_rate():
    from anticipation_addon.adapters import check

    arm = import_clip(WALK)
    scene = bpy.context.scene
    fps = scene.render.fps / scene.render.fps_base
    cap = _capture(arm)
    name = cap.names[cap.body.joints["elbow_r"]]            # the right forearm bone

    def spin(action):
        curves = _fcurves(action, arm, f'pose.bones["{name}"].rotation_euler')
        fc = curves[0]
        n = len(fc.keyframe_points)
        co = np.empty(2 * n, np.float32)
        fc.keyframe_points.foreach_get("co", co)
        frames = co[0::2]
        co[1::2] = np.radians(5.0) * (frames - frames[0])      # 5 degrees a frame about its own X
        fc.keyframe_points.foreach_set("co", co)
        for k in range(3):
            if k:
                c = curves[k]
                v = np.empty(2 * len(c.keyframe_points), np.float32)
                c.keyframe_points.foreach_get("co", v)
                v[1::2] = 0.0
                c.keyframe_points.foreach_set("co", v)
                c.update()
        fc.update()

    result = _fake_result(arm, {"recognize": 100, "sustain": 140, "impact": 150, "return": 200}, spin)
    bpy.context.scene.frame_set(1)
    arm.pose.bones[name].rotation_mode = "XYZ"   # only X turns: the Euler order does not matter
    rep = check.check_result(result, scene, cap)
    b = rep["figures"]["bone_speed"]
    top = b["worst"][0]
    assert top["bone"] == name
    assert top["deg_s"] == pytest.approx(5.0 * fps, rel=1e-3)
    assert b["pass"] is (5.0 * fps <= b["bound"])


def test_a_simulated_impact_is_judged_by_its_markers():
    """A physics bake (Section V-C) is marked ``contact`` and ``release``: a bone spun fast between them
    (the ball's hit) is left out of the speed bound, the same spin elsewhere is flagged, and the return is
    measured from the release."""
    from anticipation_addon.adapters import check

    arm = import_clip(WALK)
    scene = bpy.context.scene
    fps = scene.render.fps / scene.render.fps_base
    cap = _capture(arm)
    name = cap.names[cap.body.joints["elbow_r"]]            # the right forearm bone
    phases = {"recognize": 100, "sustain": 140, "impact": 150, "return": 220}

    def spin_between(lo: int, hi: int):
        def edit(action):
            fc = _fcurves(action, arm, f'pose.bones["{name}"].rotation_euler')[0]
            co = np.empty(2 * len(fc.keyframe_points), np.float32)
            fc.keyframe_points.foreach_get("co", co)
            frames = co[0::2]
            # 30 degrees a frame (3,600 deg/s at 120 fps) from lo to hi, then held there
            co[1::2] += np.radians(30.0) * np.clip(frames - lo, 0, hi - lo)
            fc.keyframe_points.foreach_set("co", co)
            fc.update()
        return edit

    arm.pose.bones[name].rotation_mode = "XYZ"
    inside = _fake_result(arm, {**phases, "contact": 151, "release": 158}, spin_between(151, 157), "hit")
    rep = check.check_result(inside, scene, cap)
    b = rep["figures"]["bone_speed"]
    assert rep["phases"]["contact"] == 151 and rep["phases"]["release"] == 158
    assert b["pass"] and b["value"] < 30.0 * fps / 2, b
    assert all(not 150 <= w["frame"] <= 157 for w in b["worst"])
    outside = _fake_result(arm, dict(phases), spin_between(120, 126), "kin")
    b = check.check_result(outside, scene, cap)["figures"]["bone_speed"]
    assert not b["pass"] and b["worst"][0]["bone"] == name
    assert b["worst"][0]["deg_s"] >= 0.9 * 30.0 * fps          # the spin, on top of the capture's own turn


def _root_step(arm, cap, world: tuple[float, float, float], at: int):
    """An edit moving the root bone by ``world`` metres (world axes) from frame ``at`` on."""
    root = cap.names[cap.body.pelvis_bone]
    ml = np.array(arm.data.bones[root].matrix_local, float)[:3, :3]
    mw = np.array(arm.matrix_world, float)[:3, :3]
    offset = np.linalg.solve(mw @ ml, np.asarray(world, float) / cap.metres_per_unit)

    def shift(action):
        for k, fc in _fcurves(action, arm, f'pose.bones["{root}"].location').items():
            n = len(fc.keyframe_points)
            co = np.empty(2 * n, np.float32)
            fc.keyframe_points.foreach_get("co", co)
            co[1::2] += np.where(co[0::2] >= at, offset[k], 0.0).astype(np.float32)
            fc.keyframe_points.foreach_set("co", co)
            fc.update()

    return shift


def test_a_planted_foot_that_slides_is_measured():
    from anticipation_addon.adapters import check

    arm = import_clip("eyesjapan_fighting-31-syotei-yokoyama")
    scene = bpy.context.scene
    fps = scene.render.fps / scene.render.fps_base
    cap = _capture(arm)
    step_m, at = 0.05, 140
    # The root moved 5 cm along world X from the sustain key on: every planted foot slides 5 cm
    # horizontally, and every bone head jumps 5 cm in one frame at the key.
    result = _fake_result(arm, {"recognize": 120, "sustain": at, "impact": 155, "return": 190},
                          _root_step(arm, cap, (step_m, 0.0, 0.0), at))
    rep = check.check_result(result, scene, cap)
    f = rep["figures"]
    planted = [s for s in quality.SIDES if f[f"planted_slide_{s}"]["planted_frames"] > at - 120]
    assert planted, "the capture plants a foot across the step"
    for s in planted:
        assert f[f"planted_slide_{s}"]["value"] == pytest.approx(step_m, abs=2e-3)
        assert f[f"planted_slide_{s}"]["pass"] is False
        assert abs(f[f"planted_lift_{s}"]["value"]) < 1e-3      # moved sideways only
    seam = f["seam_sustain_position"]
    assert seam["pass"] is False and seam["value"] >= 0.8 * step_m * fps
    assert f["seam_recognize_position"]["pass"] is True


def test_a_body_lifted_off_the_floor_is_measured():
    from anticipation_addon.adapters import check

    arm = import_clip("eyesjapan_fighting-01-provocation-takiguchi")
    scene = bpy.context.scene
    cap = _capture(arm)
    lift_m, at = 0.03, 200
    result = _fake_result(arm, {"recognize": 180, "sustain": 210, "impact": 215, "return": 250},
                          _root_step(arm, cap, (0.0, 0.0, lift_m), at), threat="up")
    rep = check.check_result(result, scene, cap)
    f = rep["figures"]
    for s in quality.SIDES:
        h = f[f"foot_height_impact_{s}"]
        assert h["value"] - h["capture"] == pytest.approx(lift_m, abs=1e-3)
        if f[f"planted_lift_{s}"]["planted_frames"]:
            assert f[f"planted_lift_{s}"]["value"] == pytest.approx(lift_m, abs=1e-3)
            assert f[f"planted_lift_{s}"]["pass"] is False


def test_a_return_that_turns_away_from_the_capture_is_flagged():
    from anticipation_addon.adapters import bake, check

    arm = import_clip("eyesjapan_fighting-01-provocation-takiguchi")
    scene = bpy.context.scene
    cap = _capture(arm)
    name = cap.names[cap.body.joints["elbow_l"]]
    hold, ret = 230, 260
    grow_from = 240

    def turn(action):
        fc = _fcurves(action, arm, f'pose.bones["{name}"].rotation_euler')[0]
        n = len(fc.keyframe_points)
        co = np.empty(2 * n, np.float32)
        fc.keyframe_points.foreach_get("co", co)
        co[1::2] += (np.radians(4.0) * np.clip(co[0::2] - grow_from, 0, None)).astype(np.float32)
        fc.keyframe_points.foreach_set("co", co)
        fc.update()

    result = _fake_result(arm, {"recognize": 180, "sustain": 210, "impact": 215, "return": ret}, turn,
                          threat="away")
    result[bake.REPORT] = json.dumps({"timing": {"hold_end": float(hold)}})   # where the hold ends
    rep = check.check_result(result, scene, cap)
    r = rep["figures"]["return_monotonic"]
    assert r["pass"] is False
    assert r["frames_growing"][0] == grow_from + 1 and r["frames_growing"][-1] == ret


def test_the_capture_against_itself_passes_every_bound():
    from anticipation_addon.adapters import check

    arm = import_clip("eyesjapan_fighting-01-provocation-takiguchi")   # stands with both feet down
    cap = _capture(arm)
    mpu, m, bm = cap.metres_per_unit, cap.motion, cap.body
    low = {s: m.points[:, bm.feet[s], 2].min(1) * mpu for s in quality.SIDES}
    down = np.all([np.abs(low[s] - np.percentile(low[s], quality.FLOOR_PERCENTILE)) < 0.008
                   for s in quality.SIDES], axis=0)
    k = next(i for i in range(60, len(down) - 60) if down[i] and down[i + 4])   # both feet down at both keys
    f0 = int(m.frames[k])
    result = _fake_result(arm, {"recognize": f0 - 15, "sustain": f0, "impact": f0 + 4, "return": f0 + 40})
    rep = check.check_result(result, bpy.context.scene, cap)
    assert rep["pass"], rep["failed"]
    speed = rep["figures"]["bone_speed"]
    assert speed["value"] == pytest.approx(speed["capture_fastest"])


# ---------------------------------------------------------------------------------------------------
# Pure geometry against analytic answers
# ---------------------------------------------------------------------------------------------------

def test_swept_contact_finds_a_ball_that_jumps_past_a_thin_limb_between_frames():
    # A 5 cm ball moving 1 m a frame along X past a 3 cm capsule on the Z axis: per-frame samples at
    # x = -0.5 and +0.5 miss it; the contact is when the centres are 8 cm apart, 0.42 of the frame in.
    ball = np.array([[-0.5, 0.0, 0.5], [0.5, 0.0, 0.5]])
    caps = np.tile(np.array([[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]]), (2, 1, 1, 1))
    hit = quality.swept_first_contact(ball, 0.05, caps, np.array([0.03]), substeps=64)
    assert hit is not None and hit[0] == 0
    assert hit[1] == pytest.approx(0.42, abs=1.0 / 64)
    assert quality.swept_first_contact(ball, 0.05, caps, np.array([0.03]), substeps=1) is None


def test_angular_velocity_matches_scipy_rotation_vectors():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    r0 = Rotation.random(50, random_state=4)
    step = Rotation.from_rotvec(rng.normal(size=(50, 3)) * 0.8)      # up to ~2.5 rad a frame
    rot = np.stack([r0.as_matrix(), (step * r0).as_matrix()])[:, :, None].reshape(2, 50, 3, 3)
    om = quality.angular_velocity(rot, fps=30.0)[0]
    assert np.allclose(om, np.degrees(step.as_rotvec()) * 30.0, atol=1e-6)


def test_support_margin_inside_outside_and_on_a_line():
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    assert quality.support_margin(np.array([0.5, 0.3]), square) == pytest.approx(0.3)
    assert quality.support_margin(np.array([2.0, 2.0]), square) == pytest.approx(-np.sqrt(2))
    line = np.array([[0, 0], [1, 0]], float)            # one foot seen as heel and toe
    assert quality.support_margin(np.array([0.5, 0.2]), line) == pytest.approx(-0.2)


def test_the_sweep_imports_a_clip_resampled_to_the_scene_rate():
    sys.path.insert(0, str(ROOT / "tools"))
    import sweep

    path = sweep.MOCAP / f"{WALK}.bvh"
    if not path.exists():
        pytest.skip(f"real mocap not found at {path}")
    n, dt = sweep.bvh_header(path)
    for fps in (24, 60):
        arm = sweep.import_at(path, fps)
        start, end = arm.animation_data.action.frame_range
        assert bpy.context.scene.render.fps == fps
        # 343 frames at 120 fps last 2.85 s: 68.4 frames at 24 fps, 171 at 60.
        assert end - start == pytest.approx((n - 1) * dt * fps, abs=1.0)


# ---------------------------------------------------------------------------------------------------
# The issue's reproduction
# ---------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def walk_bake(addon):
    from anticipation_addon.adapters.bake import bake_threat, create_threat

    arm = import_clip(WALK)
    scene = bpy.context.scene
    obj = create_threat(arm, scene, frame=150, azimuth_deg=0.0, speed=26.0, size=0.5, ttc=0.5)
    return bake_threat(obj, scene)


def test_issue_11_pelvis_pop_at_the_sustain_key_is_gone(walk_bake):
    from anticipation_addon.adapters import check

    rep = check.check_result(walk_bake.action, bpy.context.scene)
    f = rep["figures"]
    # ISSUE 11 REPRODUCTION, flipped with the fix: the synthesis used to drop the pelvis's balance shift
    # to zero in one frame at the sustain key (frame 146), the hips jumping about 15 cm between frames
    # 145 and 146 (16 m/s against the capture's 1.6).  Now the shift eases out before the key: the seam
    # holds and the pelvis's peak is of the capture's order, not at the key.
    assert f["seam_sustain_position"]["pass"] is True
    assert f["seam_sustain_angular"]["pass"] is True
    assert f["pelvis_speed"]["value"] < 5 * f["pelvis_speed"]["capture"]
    assert not 145 <= f["pelvis_speed"]["frame"] <= 146
    # The ball's swept path first touches the body within two frames of the bake's own impact frame.
    assert abs(f["first_contact"]["frame"] - 150) < 2
    lines = quality.readout(rep)
    assert 5 <= len(lines) <= 8 and any("pelvis peak" in line for line in lines)


# ---------------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------------

def _run(*args) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "anticipation_addon", *map(str, args)], capture_output=True,
                          text=True, cwd=str(ROOT), env=env, timeout=300)


@pytest.fixture(scope="module")
def baked_file(walk_bake, tmp_path_factory):
    d = tmp_path_factory.mktemp("check_cli")
    out = d / "baked.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(out), copy=True)
    ensure_registered()
    return out


def test_check_command_on_a_baked_file(baked_file, tmp_path):
    js = tmp_path / "check.json"
    proc = _run("check", baked_file, "--json", js)
    assert proc.returncode == 1, proc.stderr       # the walk's bake fails bounds (issue 11)
    assert "pelvis peak" in proc.stdout and "first contact" in proc.stdout
    rep = json.loads(js.read_text())
    assert rep["threat"] == "threat" and rep["pass"] is False
    assert all({"value", "bound", "pass"} <= set(f) for f in rep["figures"].values())


def test_check_command_bad_input_is_one_line(baked_file, tmp_path):
    proc = _run("check", baked_file, "--threat", "nosuch")
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "no bake result for threat 'nosuch'" in proc.stderr
    import_clip(WALK)
    plain = tmp_path / "plain.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(plain), copy=True)
    proc = _run("check", plain)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert "no baked anticipation" in proc.stderr
