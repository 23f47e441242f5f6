"""The committed sample scenes (sample_blends/) and the headless Workbench render helpers.

Everything is measured on Blender's own evaluation (``frame_set`` + pose bones) of the committed files,
in metres: the Rigify meta-rig is built in metres and the files use a unit scale of 1.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "sample_blends"
SCRIPT = SAMPLES / "make_samples.py"
NAMES = ("guard", "walk")
#: A sole point touches the floor when it is within this of its height with the foot flat on the floor.
CONTACT_M = 0.01


def _open(path: Path):
    import bpy

    bpy.ops.wm.open_mainfile(filepath=str(path))
    scene = bpy.context.scene
    arms = [o for o in scene.objects if o.type == "ARMATURE"]
    return scene, arms


def _fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


def _evaluate(scene, arm) -> dict[str, np.ndarray]:
    """World positions (metres) per frame of the pelvis and each foot's heel, ball and toe tip."""
    frames = np.arange(scene.frame_start, scene.frame_end + 1)
    pts = {k: np.empty((len(frames), 3)) for k in
           ("pelvis", "heel.L", "ball.L", "tip.L", "heel.R", "ball.R", "tip.R")}
    for i, f in enumerate(frames):
        scene.frame_set(int(f))
        m = np.array(arm.matrix_world)
        pb = arm.pose.bones

        def world(v, m=m):
            return m[:3, :3] @ np.array(v) + m[:3, 3]

        pts["pelvis"][i] = world(pb["spine"].head)
        for s in "LR":
            heel = pb[f"heel.02.{s}"]
            pts[f"heel.{s}"][i] = world(0.5 * (np.array(heel.head) + np.array(heel.tail)))
            pts[f"ball.{s}"][i] = world(pb[f"toe.{s}"].head)
            pts[f"tip.{s}"][i] = world(pb[f"toe.{s}"].tail)
    pts["frames"] = frames
    return pts


def _rest_heights(arm) -> dict[str, float]:
    """Height of each sole point with the foot flat (the rest pose stands on the floor)."""
    bones = arm.data.bones
    m = np.array(arm.matrix_world)
    out = {}
    for s in "LR":
        heel = bones[f"heel.02.{s}"]
        heel_mid = 0.5 * (np.array(heel.head_local) + np.array(heel.tail_local))
        out[f"heel.{s}"] = (m @ np.array([*heel_mid, 1]))[2]
        out[f"ball.{s}"] = (m @ np.array([*bones[f"toe.{s}"].head_local, 1]))[2]
        out[f"tip.{s}"] = (m @ np.array([*bones[f"toe.{s}"].tail_local, 1]))[2]
    return out


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) index ranges of the True runs of ``mask``."""
    padded = np.concatenate([[False], mask, [False]])
    edges = np.flatnonzero(np.diff(padded.astype(int)))
    return list(zip(edges[0::2], edges[1::2], strict=True))


@pytest.fixture(scope="module")
def measured():
    """Each committed sample opened once and evaluated on every frame."""
    out = {}
    for name in NAMES:
        path = SAMPLES / f"{name}.blend"
        assert path.exists(), f"{path} is missing: run `.venv/bin/python sample_blends/make_samples.py`"
        scene, arms = _open(path)
        assert len(arms) == 1
        out[name] = {"pts": _evaluate(scene, arms[0]), "rest": _rest_heights(arms[0]), "fps": _fps(scene)}
    return out


@pytest.mark.parametrize("name", NAMES)
def test_sample_is_small_with_one_rig_an_action_at_120_fps_and_a_bound_mannequin(name):
    path = SAMPLES / f"{name}.blend"
    assert path.stat().st_size < 2_000_000
    scene, arms = _open(path)
    assert len(arms) == 1
    arm = arms[0]
    assert arm.name == "Mannequin"
    assert arm.animation_data is not None and arm.animation_data.action is not None
    assert arm.animation_data.action.name == name
    assert _fps(scene) == pytest.approx(120.0)
    duration = (scene.frame_end - scene.frame_start) / _fps(scene)
    assert 3.5 <= duration <= 4.5
    assert scene.unit_settings.scale_length == pytest.approx(1.0)
    # The Rigify human meta-rig: its spine, arm and leg bones are all there.
    for bone in ("spine", "spine.006", "upper_arm.L", "forearm.R", "thigh.L", "shin.R", "foot.L", "toe.R"):
        assert bone in arm.data.bones
    # A mesh that deforms with the rig: an Armature modifier on it and vertex groups named after bones.
    bodies = [o for o in scene.objects if o.type == "MESH" and any(
        m.type == "ARMATURE" and m.object == arm for m in o.modifiers)]
    assert len(bodies) == 1
    groups = {g.name for g in bodies[0].vertex_groups}
    assert {"spine.006", "hand.L", "shin.R", "foot.L"} <= groups <= set(arm.data.bones.keys())
    assert scene.camera is not None
    assert any(o.type == "LIGHT" for o in scene.objects)
    # The body really moves with the bones: the head's vertices follow the head bone between two frames.
    import bpy

    body = bodies[0]
    head_idx = body.vertex_groups["spine.006"].index
    verts = [v.index for v in body.data.vertices if any(g.group == head_idx for g in v.groups)]
    centres = []
    for f in (scene.frame_start, scene.frame_start + 200):
        scene.frame_set(f)
        mesh = body.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
        centres.append(np.mean([tuple(body.matrix_world @ mesh.vertices[i].co) for i in verts], axis=0)
                       - np.array(arm.matrix_world @ arm.pose.bones["spine.006"].head))
        body.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh_clear()
    assert np.linalg.norm(centres[0] - centres[1]) < 0.02  # the head mesh stays on the head bone


@pytest.mark.parametrize("name", NAMES)
def test_feet_do_not_slide_while_on_the_ground(measured, name):
    """Every sole point that touches the floor stays put (< 1 cm) until it lifts off again."""
    pts, rest = measured[name]["pts"], measured[name]["rest"]
    n_runs = 0
    for key, flat_z in rest.items():
        p = pts[key]
        assert p[:, 2].min() > flat_z - 0.005, f"{name}: {key} goes through the floor"
        for a, b in _runs(p[:, 2] < flat_z + CONTACT_M):
            drift = np.linalg.norm(p[a:b, :2] - p[a, :2], axis=1).max()
            assert drift < 0.01, f"{name}: {key} slides {drift * 100:.1f} cm on frames {a + 1}-{b}"
            n_runs += 1
    assert n_runs >= 6


def _stances(pts, rest, side: str) -> list[tuple[int, int]]:
    """Stance phases of a foot: frames where its heel or ball is on the floor, at least 0.1 s long."""
    heel = pts[f"heel.{side}"][:, 2] < rest[f"heel.{side}"] + CONTACT_M
    ball = pts[f"ball.{side}"][:, 2] < rest[f"ball.{side}"] + CONTACT_M
    return [(a, b) for a, b in _runs(heel | ball) if b - a >= 12]


def test_walk_alternates_stance_feet_and_advances_at_1_3_m_per_s(measured):
    m = measured["walk"]
    pts, rest, fps = m["pts"], m["rest"], m["fps"]
    stance = {s: np.zeros(len(pts["frames"]), bool) for s in "LR"}
    for s in "LR":
        for a, b in _stances(pts, rest, s):
            stance[s][a:b] = True
    assert (stance["L"] | stance["R"]).all(), "some frame has no foot on the ground"
    only_l, only_r = stance["L"] & ~stance["R"], stance["R"] & ~stance["L"]
    # Single support alternates L, R, L, R ...: at least 6 single-support phases (about 8 steps).
    phases = sorted([(a, "L") for a, _ in _runs(only_l)] + [(a, "R") for a, _ in _runs(only_r)])
    sides = [s for _, s in phases]
    assert len(sides) >= 6
    assert all(x != y for x, y in zip(sides, sides[1:], strict=False))
    # Average speed of the pelvis over the clip, and of the footprints (first to last plant of each foot).
    pelvis = pts["pelvis"]
    duration = (len(pelvis) - 1) / fps
    speed = np.linalg.norm(pelvis[-1, :2] - pelvis[0, :2]) / duration
    assert speed == pytest.approx(1.3, abs=0.1)
    for s in "LR":
        runs = _stances(pts, rest, s)
        full = [(a, b) for a, b in runs if a > 0 and b < len(pelvis)]
        first, last = full[0], full[-1]
        mid = [(a + b) // 2 for a, b in (first, last)]
        dist = np.linalg.norm(pts[f"heel.{s}"][mid[1], :2] - pts[f"heel.{s}"][mid[0], :2])
        assert dist / ((mid[1] - mid[0]) / fps) == pytest.approx(1.3, abs=0.1)


def test_guard_plants_both_feet_and_takes_one_20_cm_step(measured):
    m = measured["guard"]
    pts, rest = m["pts"], m["rest"]
    n = len(pts["frames"])
    right = _stances(pts, rest, "R")
    assert right == [(0, n)], "the rear (right) foot stays planted for the whole clip"
    left = _stances(pts, rest, "L")
    assert len(left) == 2, "the lead foot lifts once and replants"
    before = pts["heel.L"][left[0][0]:left[0][1], :2].mean(axis=0)
    after = pts["heel.L"][left[1][0]:left[1][1], :2].mean(axis=0)
    assert 0.15 < np.linalg.norm(after - before) < 0.25
    gap = left[1][0] - left[0][1]
    assert gap / m["fps"] > 0.2  # really in the air for a while
    assert pts["heel.L"][left[0][1]:left[1][0], 2].max() > rest["heel.L"] + 0.04
    # Weight shift: the pelvis moves side to side by several centimetres.
    assert np.ptp(pts["pelvis"][:, 0]) > 0.06


def test_regenerating_gives_the_same_samples(tmp_path, measured):
    """The script is deterministic: a fresh build (with this Blender, into a tmp dir) matches the commit."""
    committed = {}
    for name in NAMES:
        scene, (arm,) = _open(SAMPLES / f"{name}.blend")
        committed[name] = ([(b.name, b.parent.name if b.parent else None) for b in arm.data.bones],
                           (scene.frame_start, scene.frame_end))
    proc = subprocess.run([sys.executable, str(SCRIPT), "--here", "-o", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in NAMES:
        path = tmp_path / f"{name}.blend"
        assert path.stat().st_size < 2_000_000
        scene, (arm,) = _open(path)
        bones = [(b.name, b.parent.name if b.parent else None) for b in arm.data.bones]
        assert bones == committed[name][0]
        assert (scene.frame_start, scene.frame_end) == committed[name][1]
        assert arm.animation_data.action.name == name
        # Same motion: the sole and pelvis points agree with the committed file within 0.1 mm.
        fresh = _evaluate(scene, arm)
        for key, values in measured[name]["pts"].items():
            if key != "frames":
                np.testing.assert_allclose(fresh[key], values, atol=1e-4, err_msg=f"{name}: {key}")


def test_render_guard_with_overlays(tmp_path):
    """Workbench renders a frame with the support polygon and COM marker in their own colours."""
    import bpy

    from anticipation_addon.adapters import render

    scene, (arm,) = _open(SAMPLES / "guard.blend")
    scene.frame_set(100)
    feet = []
    for s in "LR":
        for bone, end in ((f"heel.02.{s}", "head"), (f"heel.02.{s}", "tail"), (f"toe.{s}", "tail")):
            v = arm.matrix_world @ getattr(arm.pose.bones[bone], end)
            feet.append((v.x, v.y))
    from scipy.spatial import ConvexHull

    feet = np.array(feet)
    hull = feet[ConvexHull(feet).vertices]
    magenta, green = (1.0, 0.0, 1.0), (0.0, 1.0, 0.0)
    poly = render.make_polygon_object("Support polygon", hull, 0.003, magenta)
    pelvis = arm.matrix_world @ arm.pose.bones["spine"].head
    marker = render.make_marker_object("COM", (pelvis.x, pelvis.y, 0.03), 0.04, green)
    coll = bpy.data.collections[render.OVERLAY_COLLECTION]
    assert {poly.name, marker.name} <= set(coll.objects.keys())

    paths = render.render_frames(scene, [100], tmp_path, "guard", resolution=(320, 240))
    assert paths == [tmp_path / "guard_0100.png"] and paths[0].exists()
    rgba = render.read_png(paths[0]).astype(int)
    assert rgba.shape == (240, 320, 4)
    r, g, b = rgba[..., 0], rgba[..., 1], rgba[..., 2]
    assert ((r > 120) & (b > 120) & (g < 60)).sum() >= 30, "the magenta support polygon is not visible"
    assert ((g > 120) & (r < 60) & (b < 60)).sum() >= 10, "the green COM marker is not visible"
    assert scene.frame_current == 100  # the scene's frame is restored

    strip = render.compose_strip([paths[0], paths[0]], tmp_path / "strip.png", gap=4)
    assert render.read_png(strip).shape == (240, 644, 4)

    assert render.clear_overlays() == 2
    assert render.OVERLAY_COLLECTION not in bpy.data.collections
    assert "Support polygon" not in bpy.data.meshes and "COM" not in bpy.data.materials
    assert len([o for o in scene.objects if o.type == "ARMATURE"]) == 1  # the user's objects stay


def test_script_builds_a_sample_from_a_users_bvh(tmp_path):
    """``--bvh``: Blender's importer plus a capsule mannequin bound to the capture's own bones."""
    from conftest import clip_path

    clip = clip_path("cmu_02_01_walk")
    out = tmp_path / "walk_capture.blend"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--bvh", str(clip), "-o", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert out.stat().st_size < 2_000_000
    import bpy

    scene, (arm,) = _open(out)
    assert arm.animation_data.action is not None
    assert _fps(scene) == pytest.approx(120.0, rel=1e-3)  # the clip's own rate (0.008333 s frames)
    assert scene.frame_end - scene.frame_start + 1 >= 340  # the clip's 343 frames
    (body,) = [o for o in scene.objects if o.type == "MESH" and any(
        m.type == "ARMATURE" and m.object == arm for m in o.modifiers)]
    assert {g.name for g in body.vertex_groups} <= set(arm.data.bones.keys())
    # The hand's capsule travels with the hand bone over the clip (rigid weights, no drift).
    group = next(g for g in body.vertex_groups if "Hand" in g.name)
    verts = [v.index for v in body.data.vertices if any(x.group == group.index for x in v.groups)]
    offsets = []
    for f in (scene.frame_start, scene.frame_start + 150):
        scene.frame_set(f)
        dg = bpy.context.evaluated_depsgraph_get()
        mesh = body.evaluated_get(dg).to_mesh()
        centre = np.mean([tuple(body.matrix_world @ mesh.vertices[i].co) for i in verts], axis=0)
        body.evaluated_get(dg).to_mesh_clear()
        pb = arm.pose.bones[group.name]
        offsets.append(np.linalg.norm(centre - np.array(arm.matrix_world @ pb.head)))
    assert abs(offsets[0] - offsets[1]) < 1e-3 * max(offsets[0], 1.0)
    assert scene.camera is not None
