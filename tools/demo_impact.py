"""Stage 4 of `make demo`: the physical impact (Section V-C) and the return, on the walking sample mid-stride.

A frontal volleyball at the head of the walking sample (``sample_blends/walk.blend``), its impact on a
mid-stride frame (one foot in the air), baked with the rigid-body ragdoll (``physics=ImpactSettings()``),
then the same threat and physics on the unmodified capture (``ImpactSettings(anticipation=False)``).
It writes to the output folder:

* ``fig9.png``, like the paper's Fig. 9: the top row mocap, anticipation, physics and blend frames, each
  coloured as the curves of Fig. 6 (blue motion capture, orange anticipatory response, red dynamic
  response, black blended transition), the ball in green; the bottom row the return frame by frame
  (every :data:`RETURN_STEP` th frame from the release to the first frame back on the capture);
* ``with_without.png``: the contact frame with and without anticipation, side by side;
* ``bone_speeds.png`` (needs matplotlib): each bone's angular speed against the capture's over the
  threat's window, measured by the ``check`` instrument (:func:`anticipation_addon.adapters.figures.
  bone_speed_series`), with the speed budget of issue 11.

The camera follows the character's pelvis from the front and its left (the sample's own camera constraint is
muted meanwhile).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import bpy
import numpy as np
from mathutils import Matrix, Vector

from anticipation_addon.adapters import render
from anticipation_addon.adapters.analysis import analyse
from anticipation_addon.adapters.bake import BakeResult, bake_threat, create_threat
from anticipation_addon.adapters.impact import ImpactSettings
from anticipation_addon.core.figure_geometry import side_by_side, stacked
from anticipation_addon.core.png import write_png

#: Fig. 6's colours: motion capture, anticipatory response, dynamic response, blended transition.
MOCAP = (0.20, 0.40, 0.95, 1.0)
ANTICIPATION = (1.0, 0.50, 0.08, 1.0)
PHYSICS = (0.90, 0.08, 0.08, 1.0)
BLEND = (0.10, 0.10, 0.11, 1.0)
BALL = (0.15, 0.80, 0.20, 1.0)
TEXT = (0.02, 0.02, 0.02, 1.0)
#: The bottom row of fig9.png shows every RETURN_STEP-th frame of the return.
RETURN_STEP = 5
#: The camera: azimuth from the character's facing toward its left and elevation (degrees), distance
#: (metres) from the pelvis, and the height it looks at.
VIEW_AZ_DEG, VIEW_EL_DEG, VIEW_DIST_M, LOOK_AT_M = 60.0, 8.0, 4.3, 1.12
CELL = (250, 360)


def mid_stride_frame(arm: bpy.types.Object, scene: bpy.types.Scene, near: int) -> int:
    """The frame nearest ``near`` in the middle of a single-support phase (one foot in the air)."""
    a = analyse(arm, scene)
    frames = np.asarray(a.data.frames)
    single = a.support.planted["l"] ^ a.support.planted["r"]
    best, best_d = None, None
    k = 0
    while k < len(single):
        if not single[k]:
            k += 1
            continue
        j = k
        while j < len(single) and single[j]:
            j += 1
        mid = (k + j - 1) // 2
        d = abs(frames[mid] - near)
        if best is None or d < best_d:
            best, best_d = int(frames[mid]), d
        k = j
    if best is None:
        raise SystemExit("demo: the walking sample has no single-support phase")
    return best


class FollowCamera:
    """Moves the scene camera with the character's pelvis for each rendered frame; puts it back after."""

    def __init__(self, scene: bpy.types.Scene, arm: bpy.types.Object, facing: np.ndarray) -> None:
        self.scene, self.arm = scene, arm
        self.cam = scene.camera
        self.saved = (self.cam.matrix_world.copy(), self.cam.data.lens)
        self.muted = [c for c in self.cam.constraints if not c.mute]
        for c in self.muted:    # the sample's own follow constraint: this camera does the following
            c.mute = True
        self.root = next(b for b in arm.pose.bones if b.parent is None)
        f = np.array([facing[0], facing[1], 0.0])
        f /= np.linalg.norm(f)
        left = np.array([-f[1], f[0], 0.0])
        az, el = math.radians(VIEW_AZ_DEG), math.radians(VIEW_EL_DEG)
        self.offset = VIEW_DIST_M * (math.cos(el) * (math.cos(az) * f + math.sin(az) * left)
                                     + math.sin(el) * np.array([0.0, 0.0, 1.0]))

    def aim(self) -> np.ndarray:
        """Point the camera at the pelvis of the current frame; returns the pelvis (world)."""
        p = np.array(self.arm.matrix_world @ self.root.head, float)
        target = np.array([p[0], p[1], LOOK_AT_M])
        eye = target + self.offset
        rot = Vector((target - eye).tolist()).to_track_quat("-Z", "Y").to_matrix().to_4x4()
        self.cam.matrix_world = Matrix.Translation(Vector(eye.tolist())) @ rot
        self.cam.data.lens = 50.0
        return p

    def restore(self) -> None:
        for c in self.muted:
            c.mute = False
        self.cam.matrix_world, self.cam.data.lens = self.saved


def phase(frame: int, marks: dict[str, int]) -> tuple[str, tuple]:
    """(name, Fig. 6 colour) of ``frame`` of a physics bake with markers ``marks``."""
    if frame < marks["recognize"] or frame >= marks["return"]:
        return "mocap", MOCAP
    if frame < marks["switch"]:
        return "anticipation", ANTICIPATION
    if frame <= marks["release"]:
        return "physics", PHYSICS
    return "blend", BLEND


def render_cells(scene: bpy.types.Scene, res: BakeResult, frames: list[int], cam: FollowCamera,
                 out: Path, prefix: str, label, crop: float = 0.1) -> list[np.ndarray]:
    """Render ``frames`` of the bake ``res`` (the armature playing its result) coloured by phase, with the
    ball and a caption ``label(frame, phase name)``; returns the images, cropped to the character."""
    marks = dict(res.markers)
    marks["switch"] = int(res.report["impact"]["switch_frame"])
    meshes = [o for o in bpy.data.objects if o.type == "MESH" and any(
        m.type == "ARMATURE" and m.object == res.armature for m in o.modifiers)]
    saved = {m.name: tuple(m.color) for m in meshes}
    radius = float(res.poses.threat.radius) / res.poses.analysis.model.metres_per_unit
    fps = res.timing.fps

    def before(frame: int) -> None:
        render.clear_overlays()
        name, colour = phase(frame, marks)
        for m in meshes:
            m.color = colour
        pelvis = cam.aim()
        ball = np.array(res.flight.matrix_world.translation, float)
        near = np.linalg.norm((ball - pelvis)[:2]) < 2.2
        if frame >= marks["impact"] - 0.3 * fps and near:
            render.make_marker_object("ball", tuple(ball), radius, BALL, scene=scene)
        render.make_caption_object("caption", label(frame, name), TEXT, scene, height_frac=0.05)

    try:
        paths = render.render_frames(scene, frames, out, prefix, resolution=CELL, before_frame=before)
    finally:
        render.clear_overlays()
        for m in meshes:
            m.color = saved[m.name]
    w = CELL[0]
    return [render.read_png(p)[:, int(crop * w):int((1.0 - crop) * w), :3] for p in paths]


def fig9(scene: bpy.types.Scene, res: BakeResult, cam: FollowCamera, out: Path) -> Path:
    """The Fig. 9-like filmstrip: phases on top, the return frame by frame below."""
    m = res.markers
    imp = res.report["impact"]
    sw, contact, release, ret = imp["switch_frame"], m["contact"], m["release"], m["return"]
    fps = res.timing.fps
    top = [m["recognize"] - int(0.25 * fps), m["recognize"], (m["recognize"] + sw) // 2, sw - 1, contact,
           release, (release + ret) // 2, ret, ret + int(0.25 * fps)]
    touched = imp["first_touched"]

    def label(f: int, name: str) -> str:
        extra = f"\ntouches {touched}" if f == contact else ""
        return f"{name} {f}{extra}"

    row1 = render_cells(scene, res, sorted(set(top)), cam, out, "fig9", label)
    back = list(range(release, ret + 1, RETURN_STEP))
    if back[-1] != ret:
        back.append(ret)
    row2 = render_cells(scene, res, back, cam, out, "return", lambda f, name: f"{name} {f}")
    img = stacked([side_by_side(row1), side_by_side(row2)], gap=12)
    return write_png(out / "fig9.png", img)


def run_impact(out: Path, blend: Path, near_frame: int = 240) -> dict:
    """Stage 4 (see the module's docstring); returns the two bakes' impact reports."""
    bpy.ops.wm.open_mainfile(filepath=str(blend.resolve()))
    scene = bpy.context.scene
    arm = next(o for o in bpy.data.objects if o.type == "ARMATURE")
    bpy.context.view_layer.objects.active = arm
    if "FINISHED" not in bpy.ops.anticipation.map_rig():
        raise SystemExit("demo: the walking sample's rig could not be mapped")
    frame = mid_stride_frame(arm, scene, near_frame)
    kw = dict(frame=frame, target="head", azimuth_deg=0.0, elevation_deg=0.0, speed=26.0, size=0.5, ttc=0.5,
              startle=True)
    t0 = time.perf_counter()
    with_res = bake_threat(create_threat(arm, scene, name="ball", **kw), scene, physics=ImpactSettings())
    t1 = time.perf_counter()
    rep = with_res.report["impact"]
    print(f"impact on mid-stride frame {frame} (one foot in the air), volleyball at 26 m/s at the head: "
          f"baked with the ragdoll in {t1 - t0:.2f} s")
    for name, r in (("with anticipation", rep),):
        print(f"  {name}: first touched {r['first_touched']}, contact frame {r['contact_frame']}, release "
              f"{r['release_frame']}, ball deflected {r['deflection_deg']:.0f} deg, leaves at "
              f"{r['ball_speed_m_s']:.1f} m/s; back on the capture at frame {r['return_frame']}")
    facing = -np.asarray(with_res.poses.threat.direction, float)
    cam = FollowCamera(scene, arm, facing)
    try:
        t2 = time.perf_counter()
        path = fig9(scene, with_res, cam, out)
        print(f"filmstrip (Fig. 9; colours of Fig. 6): {path} ({time.perf_counter() - t2:.1f} s)")
        cell_with = render_cells(scene, with_res, [rep["contact_frame"]], cam, out, "with",
                                 lambda f, n: f"with anticipation\ncontact {f}: {rep['first_touched']}",
                                 crop=0.0)[0]
        without = bake_threat(create_threat(arm, scene, name="ball_without", **kw), scene,
                              physics=ImpactSettings(anticipation=False))
        rep0 = without.report["impact"]
        print(f"  without anticipation: first touched {rep0['first_touched']}, contact frame "
              f"{rep0['contact_frame']}, ball deflected {rep0['deflection_deg']:.0f} deg")
        cell_without = render_cells(scene, without, [rep0["contact_frame"]], cam, out, "without",
                                    lambda f, n: f"without anticipation\ncontact {f}: "
                                                 f"{rep0['first_touched']}", crop=0.0)[0]
        side = write_png(out / "with_without.png", side_by_side([cell_with, cell_without], gap=8))
        print(f"with and without anticipation at the contact: {side}")
    finally:
        cam.restore()
    speeds_plot(with_res, scene, out / "bone_speeds.png")
    return {"with": rep, "without": rep0, "frame": frame}


def speeds_plot(res: BakeResult, scene: bpy.types.Scene, path: Path) -> Path | None:
    """``bone_speeds.png``: each bone's angular speed in the bake and in the capture (issue 11's budget)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(no bone-speed plot: matplotlib is not installed; `pip install -r requirements-bpy50.txt` "
              "or `make demo` on a fresh checkout installs it)")
        return None
    from anticipation_addon.adapters.figures import bone_speed_series

    s = bone_speed_series(res.action, scene)
    ph = s.phases
    x = s.frames
    fig, axes = plt.subplots(2, 1, figsize=(10, 6.4), sharex=True, sharey=True, constrained_layout=True)
    switch = float(res.report["impact"]["switch_frame"])
    spans = [(ph["recognize"], switch, ANTICIPATION, "anticipation"),
             (switch, ph["release"], PHYSICS, "physics"), (ph["release"], ph["return"], BLEND, "blend")]
    win = (x >= ph["recognize"]) & (x <= ph["return"])
    for ax, data, title in ((axes[0], s.result, "bake with the ragdoll"), (axes[1], s.capture, "capture")):
        for a, b, c, name in spans:
            ax.axvspan(a, b, color=c[:3], alpha=0.12 if name != "blend" else 0.07, lw=0)
        ax.plot(x, data, color="0.75", lw=0.6)
        peak = np.nanmax(np.where(win[:, None], data, np.nan), axis=0)
        for b in np.argsort(-np.nan_to_num(peak))[:4]:
            ax.plot(x, data[:, b], lw=1.3, label=f"{s.names[b]} (peak {peak[b]:.0f})")
        ax.axhline(s.bound, color=PHYSICS[:3], ls="--", lw=1.2, label=f"budget {s.bound:.0f} deg/s")
        ax.set_title(f"{title}: fastest bone {np.nanmax(peak):.0f} deg/s over recognition to return")
        ax.set_ylabel("angular speed (deg/s)")
        ax.legend(loc="center right", fontsize=8)
        for k, name in enumerate(("recognize", "impact", "contact", "release", "return")):
            if name in ph:    # labels staggered: impact, contact and release are a few frames apart
                ax.axvline(ph[name], color="0.3", lw=0.6, ls=":")
                ax.text(ph[name], 0.98 - 0.08 * (k % 3), f" {name}", transform=ax.get_xaxis_transform(),
                        fontsize=7, va="top", color="0.3")
    axes[1].set_xlabel(f"frame ({res.timing.fps:g} fps); shaded: anticipation (orange), physics (red), "
                       f"blend (grey)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    fb = s.check["figures"]["bone_speed"]
    print(f"bone speeds (check's measure): fastest {fb['value']:.0f} deg/s against a budget of "
          f"{fb['bound']:.0f} ({'within' if fb['pass'] else 'over'}); capture's fastest "
          f"{fb['capture_fastest']:.0f}: {path}")
    return path
