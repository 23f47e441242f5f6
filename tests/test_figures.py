"""The paper's figures rendered headless with Workbench: ``python -m anticipation_addon figure4`` (Fig. 4,
Section III-C) in a subprocess, and the Fig. 2 / Fig. 5 strip (Section IV) in process, on .blend files made
from a real clip with Blender's BVH importer.  What a reader of the figure needs: the grid's layout, the
colours (origination blue, sustained orange, threat red), poses that visibly change along each row, and
the user's file, action and scene left exactly as they were."""

from __future__ import annotations

import hashlib
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

ROOT = Path(__file__).resolve().parents[1]
CLIP = "cmu_131_01_start_walk_stop_3dsmax"   # 3dsMax CMU naming; its first seconds are a stance
CELL = (120, 150)
GAP, SPLIT_GAP = 6, 18                        # the grid's layout (figures.compose_grid)
#: Mean absolute difference (0..255) between two cells that show different poses.  Two renders of the
#: same pose differ by 0; the characters and threats cover about a tenth of a cell.
MIN_CELL_DIFF = 1.0


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "anticipation_addon", "figure4", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _masks(img: np.ndarray) -> dict[str, np.ndarray]:
    """Pixels of each figure colour (Workbench object colours under the studio light)."""
    r, g, b = (img[..., k].astype(int) for k in range(3))
    return {
        "orange": (r > 170) & (g > 60) & (g < 190) & (b < 90) & (r - g > 50),
        "yellow": (r > 150) & (g > 120) & (b < 80) & (r - g < 60),
        "blue": (b > 120) & (b - r > 50) & (b - g > 20),
        "red": (r > 140) & (r - g > 35) & (np.abs(g - b) < 35),      # the see-through threat
        "green": (g > 100) & (g - r > 40) & (g - b > 20),            # the support polygon
    }


def _cell(img: np.ndarray, row: int, col: int, split_after: int | None = 0) -> np.ndarray:
    w, h = CELL
    x = col * (w + GAP) + (SPLIT_GAP - GAP if split_after is not None and col > split_after else 0)
    y = row * (h + GAP)
    return img[y:y + h, x:x + w].astype(float)


@pytest.fixture(scope="module")
def blends(tmp_path_factory) -> dict:
    """A real clip saved as .blend (no threat), the same with a threat Empty, and a file with no armature."""
    from conftest import import_clip, reset_blender

    import anticipation_addon

    tmp = tmp_path_factory.mktemp("figure4")
    registered_here = not hasattr(bpy.types.Object, "anticipation_threat")
    if registered_here:
        anticipation_addon.register()
    try:
        arm = import_clip(CLIP)
        out = {"tmp": tmp, "armature": arm.name, "action": arm.animation_data.action.name}
        out["clip"] = tmp / "clip.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(out["clip"]), copy=True)
        scene = bpy.context.scene
        scene.frame_set(60)
        arm.select_set(True)
        bpy.context.view_layer.objects.active = arm
        assert bpy.ops.anticipation.add_threat() == {"FINISHED"}
        out["threat_frame"] = bpy.context.active_object.anticipation_threat.impact_frame
        out["threat"] = tmp / "threat.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(out["threat"]), copy=True)
        reset_blender()
        bpy.ops.mesh.primitive_cube_add()
        out["no_armature"] = tmp / "cube.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(out["no_armature"]), copy=True)
    finally:
        if registered_here:
            anticipation_addon.unregister()
    return out


@pytest.fixture(scope="module")
def grid(blends) -> dict:
    """figure4 run once on the clip with no threat (the default volleyball at the head, a stance frame)."""
    from anticipation_addon.adapters.render import read_png

    png = blends["tmp"] / "fig4.png"
    before = _digest(blends["clip"])
    proc = _run(str(blends["clip"]), "-o", str(png), "--cell", f"{CELL[0]}x{CELL[1]}")
    return {"proc": proc, "png": png, "before": before,
            "img": read_png(png)[..., :3] if png.exists() else None}


def test_grid_layout_origination_and_three_rows_of_five(grid):
    proc = grid["proc"]
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout and "15 sustained poses" in proc.stdout
    img = grid["img"]
    w, h = CELL
    assert img.shape == (3 * h + 2 * GAP, 6 * w + 4 * GAP + SPLIT_GAP, 3)
    # The origination pose stands alone in the middle of the first column, in blue, under the legend.
    legend = _cell(img, 0, 0)
    assert np.mean(legend.max(axis=-1) < 200) > 0.005                     # grey to black text
    assert not any(m.any() for m in _masks(legend.astype(np.uint8)).values())
    assert np.all(_cell(img, 2, 0) == 255)
    orig = _masks(_cell(img, 1, 0))
    assert orig["blue"].mean() > 0.01 and orig["orange"].mean() < 1e-3 and orig["red"].mean() < 1e-3
    # Every other cell: an orange sustained pose with its (red) threat in view.
    for r in range(3):
        for c in range(1, 6):
            m = _masks(_cell(img, r, c))
            assert m["orange"].mean() > 0.01, (r, c)
            assert m["red"].sum() > 20, f"threat not visible in cell {(r, c)}"
            assert m["blue"].mean() < 1e-3, (r, c)


def test_poses_change_along_every_row(grid):
    img = grid["img"]
    assert img is not None, grid["proc"].stderr
    orig = _cell(img, 1, 0)
    for r in range(3):
        cells = [_cell(img, r, c) for c in range(1, 6)]
        for c, (a, b) in enumerate(zip(cells, cells[1:], strict=False)):
            diff = float(np.abs(a - b).mean())
            assert diff > MIN_CELL_DIFF, f"row {r}: cells {c + 1} and {c + 2} look the same ({diff:.2f})"
        # The bodies differ, not only the threats: compare the character's pixels (orange) themselves.
        bodies = [_masks(x.astype(np.uint8))["orange"] for x in cells]
        assert max(float(np.mean(bodies[0] != b)) for b in bodies[1:]) > 0.005, f"row {r}: same body"
    for c in range(1, 6):  # and no sustained pose is the origination pose
        assert float(np.abs(_cell(img, 1, c) - orig).mean()) > MIN_CELL_DIFF


def test_figure4_saves_nothing(grid, blends):
    assert grid["proc"].returncode == 0, grid["proc"].stderr
    assert _digest(blends["clip"]) == grid["before"]
    bpy.ops.wm.open_mainfile(filepath=str(blends["clip"]))
    arm = bpy.data.objects[blends["armature"]]
    assert [a.name for a in bpy.data.actions] == [blends["action"]]
    assert arm.animation_data.action.name == blends["action"]


def test_threat_empty_gives_the_impact_frame(blends):
    from anticipation_addon.adapters.render import read_png

    png = blends["tmp"] / "fig4_threat.png"
    proc = _run(str(blends["threat"]), "-o", str(png), "--cell", "64x80")
    assert proc.returncode == 0, proc.stderr
    assert f"at frame {blends['threat_frame']:g} " in proc.stdout
    assert "Threat" in proc.stdout  # the poses are those of the file's threat Empty
    assert read_png(png).shape[:2] == (3 * 80 + 2 * GAP, 6 * 64 + 4 * GAP + SPLIT_GAP)


@pytest.mark.parametrize("case", ["no_armature", "missing_file", "bad_cell", "frame_outside"])
def test_bad_input_one_line_error_and_no_png(blends, case):
    png = blends["tmp"] / f"bad_{case}.png"
    args = {
        "no_armature": [str(blends["no_armature"])],
        "missing_file": [str(blends["tmp"] / "nope.blend")],
        "bad_cell": [str(blends["clip"]), "--cell", "big"],
        "frame_outside": [str(blends["clip"]), "--frame", "99999"],
    }[case]
    proc = _run(*args, "-o", str(png))
    assert proc.returncode != 0
    errors = [ln for ln in proc.stderr.splitlines() if "error" in ln.lower() and "EGL" not in ln]
    assert len(errors) == 1, proc.stderr
    assert {"no_armature": "no armature", "missing_file": "no such file", "bad_cell": "WIDTHxHEIGHT",
            "frame_outside": "outside"}[case] in errors[0]
    assert not png.exists()


# --------------------------------------------------------------------------------------------------------
# In process: posing without touching the action, and the Fig. 2 / 5 strip
# --------------------------------------------------------------------------------------------------------

def _datablocks() -> dict[str, int]:
    """How many datablocks of each kind the file has (Blender's own "Render Result" image aside)."""
    out = {k: len(getattr(bpy.data, k)) for k in ("actions", "objects", "meshes", "materials", "scenes",
                                                    "worlds", "cameras", "curves", "collections")}
    out["images"] = sum(1 for i in bpy.data.images if i.type != "RENDER_RESULT")
    return out


def _pose_matrices(obj) -> np.ndarray:
    buf = np.empty(len(obj.pose.bones) * 16, np.float32)
    obj.pose.bones.foreach_get("matrix", buf)
    return buf.reshape(-1, 4, 4)


@pytest.fixture
def clip_arm():
    from conftest import import_clip

    import anticipation_addon

    registered_here = not hasattr(bpy.types.Object, "anticipation_threat")
    if registered_here:
        anticipation_addon.register()
    try:
        arm = import_clip(CLIP)
        bpy.context.scene.frame_set(40)
        yield arm
    finally:
        if registered_here:
            anticipation_addon.unregister()


def test_posed_shows_the_pose_and_restores_the_action(clip_arm):
    from anticipation_addon import compat
    from anticipation_addon.adapters.analysis import analyse
    from anticipation_addon.adapters.figures import pose_world_matrices, posed
    from anticipation_addon.core.anticipation import frame_channels
    from anticipation_addon.core.fk import world_matrices

    arm = clip_arm
    a = analyse(arm, bpy.context.scene)
    action = arm.animation_data.action
    slot = arm.animation_data.action_slot.identifier if compat.HAS_SLOTTED_ACTIONS else None
    counts, before = _datablocks(), _pose_matrices(arm)
    pose = frame_channels(a.data.pose, 200)   # another frame's pose, shown at the current frame 40
    expected = world_matrices(a.model.skeleton, pose)[0]
    with posed(arm, pose):
        got = pose_world_matrices(arm, a.model.skeleton.names)
        assert arm.animation_data.action != action
    height = a.model.height_units
    assert np.abs(got[:, :3, 3] - expected[:, :3, 3]).max() < 1e-5 * height
    assert arm.animation_data.action == action
    if slot is not None:
        assert arm.animation_data.action_slot.identifier == slot
    assert _datablocks() == counts
    np.testing.assert_allclose(_pose_matrices(arm), before, atol=1e-5 * height)


def test_balance_figure_colours_and_clean_up(clip_arm, tmp_path):
    from anticipation_addon.adapters.figures import render_balance_figure
    from anticipation_addon.adapters.render import read_png

    arm = clip_arm
    action = arm.animation_data.action
    counts, before = _datablocks(), _pose_matrices(arm)
    scenes = [s.name for s in bpy.data.scenes]
    path = render_balance_figure(arm, bpy.context.scene, tmp_path / "fig2.png", cell=CELL)
    img = read_png(path)[..., :3]
    assert img.shape == (CELL[1], 3 * CELL[0] + 2 * GAP, 3)
    cells = [_masks(_cell(img, 0, c, split_after=None).astype(np.uint8)) for c in range(3)]
    for c, colour in enumerate(("blue", "yellow", "orange")):
        assert cells[c][colour].mean() > 0.01, colour
        assert cells[c]["green"].sum() > 5, f"support polygon not visible in cell {c}"
    assert cells[0]["red"].sum() == 0 and cells[1]["red"].sum() > 20 and cells[2]["red"].sum() > 20
    # Nothing of the figure is left behind; the user's action, pose and scenes are as they were.
    assert _datablocks() == counts
    assert [s.name for s in bpy.data.scenes] == scenes
    assert arm.animation_data.action == action
    np.testing.assert_allclose(_pose_matrices(arm), before, atol=1e-5, rtol=1e-5)  # float32 matrices


# --------------------------------------------------------------------------------------------------------
# The figures' geometry and PNG writer (core, numpy only)
# --------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("channels", [3, 4])
def test_png_reads_back_exactly_with_blenders_decoder(tmp_path, channels):
    from anticipation_addon.adapters.render import read_png
    from anticipation_addon.core.png import write_png

    h, w = 37, 53
    y, x = np.mgrid[0:h, 0:w]
    img = np.stack([(3 * x + y) % 256, (x * y) % 256, (255 - 4 * y) % 256, (60 + 2 * x) % 256], axis=-1)
    img = img[..., :channels].astype(np.uint8)
    img[10:20, 5:40] = (200, 30, 90, 128)[:channels]   # flat rows (Up filter) and ramps (Sub filter)
    got = read_png(write_png(tmp_path / "sub" / "img.png", img))
    np.testing.assert_array_equal(got[..., :channels], img)
    if channels == 3:
        assert np.all(got[..., 3] == 255)
    with pytest.raises(ValueError, match="3|4"):
        write_png(tmp_path / "bad.png", img[..., :2])


def test_capsules_surround_their_segments():
    from anticipation_addon.core.figure_geometry import capsules

    a = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.5, 0.5, 0.5]])
    b = np.array([[0.0, 0.0, 2.0], [1.0, -1.0, 3.5], [0.5, 0.5, 0.5]])   # the last: a sphere
    r = np.array([0.1, 0.3, 0.2])
    verts, faces = capsules(a, b, r)
    per = len(verts) // 3
    for k in range(3):
        v = verts[k * per:(k + 1) * per]
        d = b[k] - a[k]
        t = np.clip((v - a[k]) @ d / max(d @ d, 1e-300), 0.0, 1.0)     # nearest point of the segment
        dist = np.linalg.norm(v - (a[k] + t[:, None] * d), axis=1)
        np.testing.assert_allclose(dist, r[k], rtol=1e-12, atol=1e-12)
    assert max(max(f) for f in faces) == len(verts) - 1 and min(min(f) for f in faces) == 0


def test_ortho_view_frames_every_point_below_the_caption():
    from anticipation_addon.core.figure_geometry import ortho_view

    pts = np.array([[0.0, 0.0, 0.0], [0.4, -0.2, 1.8], [-0.3, 0.5, 0.9], [0.1, 0.1, 0.05]])
    aspect, caption, margin = 0.8, 0.1, 0.06
    view = ortho_view(np.array([1.0, 2.0, -0.5]), pts, aspect, 1.0, caption, margin)
    cam = np.linalg.inv(view.matrix)
    local = (cam[:3, :3] @ pts.T).T + cam[:3, 3]                   # camera space: x right, y up, -z ahead
    assert np.all(local[:, 2] < -0.01)                              # in front of the camera
    half_h, half_w = 0.5 * view.scale, 0.5 * view.scale * aspect
    assert np.all(np.abs(local[:, 0]) <= half_w * (1 - 2 * margin) + 1e-9)
    assert np.all(local[:, 1] >= -half_h + margin * view.scale - 1e-9)
    assert np.all(local[:, 1] <= half_h - (caption + margin) * view.scale + 1e-9)
    assert np.isclose(local[:, 1].min(), -half_h + margin * view.scale)   # resting on the bottom margin


def test_stacked_puts_rows_top_to_bottom_left_aligned():
    from anticipation_addon.core.figure_geometry import stacked

    a = np.full((3, 5, 3), 10, np.uint8)
    b = np.full((2, 8, 3), 200, np.uint8)
    img = stacked([a, b], gap=4, background=(255, 255, 255))
    assert img.shape == (3 + 4 + 2, 8, 3)
    assert (img[:3, :5] == 10).all() and (img[:3, 5:] == 255).all()     # the narrower row, padded right
    assert (img[3:7] == 255).all() and (img[7:] == 200).all()


def test_caption_sits_at_the_top_of_the_camera_view_and_goes_with_the_overlays(clip_arm, tmp_path):
    """A caption is text of its colour (white here, on the empty scene's dark background) in the top band of
    the render, centred; clear_overlays removes it, its curve and its material."""
    from mathutils import Matrix, Vector

    from anticipation_addon.adapters import render

    scene = bpy.context.scene
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    eye = Vector((0.0, -800.0, 300.0))          # the CMU clip is in centimetre-like units
    aim = (Vector((0, 0, 100)) - eye).to_track_quat("-Z", "Y").to_matrix().to_4x4()
    cam.matrix_world = Matrix.Translation(eye) @ aim
    scene.render.resolution_x, scene.render.resolution_y = 200, 160   # the caption frames the render's aspect
    before = _datablocks()
    render.make_caption_object("cap", "CAPTION", (1.0, 1.0, 1.0, 1.0), scene, height_frac=0.08)
    path = render.render_frames(scene, [40], tmp_path, "cap", resolution=(200, 160))[0]
    img = render.read_png(path)[..., :3].astype(int)
    text = img.sum(axis=-1) > 450
    rows = np.flatnonzero(text.any(axis=1))
    assert len(rows) and rows.min() < 0.05 * 160 + 3 and rows.max() < 0.2 * 160, rows
    cols = np.flatnonzero(text[: int(0.2 * 160)].any(axis=0))
    assert abs((cols.min() + cols.max()) / 2 - 100) < 10            # centred
    render.clear_overlays()
    after = _datablocks()
    assert after["curves"] == before["curves"] and after["materials"] == before["materials"]
    assert after["objects"] == before["objects"]


def test_bone_speeds_are_the_angles_blender_evaluates_between_frames(clip_arm):
    """bone_speed_series gives, for each bone, the angle (deg) between its parent-relative rotations on
    successive frames times the frame rate, for the bake and for the capture, as measured here from each
    pose bone's evaluated matrix with mathutils; the budget is the check's rule."""
    from anticipation_addon import compat
    from anticipation_addon.adapters.bake import bake_threat, create_threat
    from anticipation_addon.adapters.figures import bone_speed_series
    from anticipation_addon.core import quality

    scene = bpy.context.scene
    arm = clip_arm
    source = arm.animation_data.action
    res = bake_threat(create_threat(arm, scene, frame=150, speed=26.0, startle=True, name="ball"), scene)
    s = bone_speed_series(res.action, scene)
    fps = scene.render.fps / scene.render.fps_base
    assert s.frames[0] <= res.markers["recognize"] and s.frames[-1] >= res.markers["return"]
    names = ["LeftForeArm", "RightArm", "Head", "Hips"]
    names = [n for n in names if n in arm.pose.bones] or [arm.pose.bones[5].name]
    cols = [s.names.index(n) for n in names]
    peak = int(np.nanargmax(s.result[:, cols].max(axis=1)))
    picks = s.frames[[1, len(s.frames) // 2, peak, -1]]

    def measured(action, frame: float) -> dict[str, float]:
        compat.assign_action(arm, action)
        out = {}
        rots = []
        for f in (frame - 1, frame):
            scene.frame_set(int(f))
            rots.append({n: _local(arm.pose.bones[n]) for n in names})
        for n in names:
            out[n] = math.degrees(rots[0][n].rotation_difference(rots[1][n]).angle) * fps
        return out

    for f in picks:
        i = int(np.searchsorted(s.frames, f))
        for label, action, data in (("result", res.action, s.result), ("capture", source, s.capture)):
            ref = measured(action, f)
            for n in names:
                # The check takes the angle from the trace of float32 matrices: about 1 deg/s of noise
                # on a bone that barely turns (0.06 degrees a frame at 120 fps).
                assert abs(data[i, s.names.index(n)] - ref[n]) < 3.0 + 0.01 * ref[n], (label, n, f)
    compat.assign_action(arm, res.action)
    win = (s.frames >= s.phases["recognize"]) & (s.frames <= s.phases["return"])
    fastest = float(np.nanmax(s.capture[win]))
    assert s.bound == pytest.approx(max(quality.BONE_SPEED_FACTOR * fastest, quality.BONE_SPEED_MIN_DEG_S),
                                    rel=1e-6)


def _local(pb):
    m = pb.matrix.to_3x3().normalized()
    if pb.parent is not None:
        m = pb.parent.matrix.to_3x3().normalized().inverted() @ m
    return m.to_quaternion()
