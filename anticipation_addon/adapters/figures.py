"""The paper's figures rendered headless with Workbench: the Fig. 4 grid and a Fig. 2 / Fig. 5 comparison.

* :func:`render_figure4` (Fig. 4, Section III-C): the origination pose alone on the left, then three rows
  of balanced sustained poses as one threat parameter changes: the threat's position from the
  character's right to its left (azimuth -60..+60 degrees), its speed from slow to fast (lean, Section
  III-C-1) and its size from small to large (turn, recoil and block, Sections III-C-2..4).  Each threat is
  drawn as a sphere of its radius where it is a short time before the impact, on its approach line, with
  the line behind it, so the reader sees where it comes from.
* :func:`render_balance_figure` (Figs. 2 and 5, Section IV): the origination pose (blue), the rules' pose
  before balance (yellow) and the balanced sustained pose (orange) side by side, each with the support
  polygon and the ground-projected centre of mass.

Nothing of the user's is changed.  Each pose is shown by giving the armature a temporary action
(:func:`posed`: ``write_action(..., assign=True)``, then the user's action and slot are assigned back and
the temporary action is deleted).  The character is drawn from that evaluated pose: as a snapshot of the
meshes bound to the armature (Armature modifier or parenting) when the file has any, else as capsules
around the mapped bones (with a nose, so the head's turn shows).  Everything rendered lives in a scene of
its own ("Anticipation Figure") with its own camera, world and floor; the scene and every datablock made
for the figure are removed afterwards, also on error.  Colours are Workbench object colours.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import bpy
import numpy as np

from .. import compat
from ..core import threat as core_threat
from ..core.anticipation import AnticipationPoses, anticipate, lookahead_frames
from ..core.figure_geometry import (
    LEAD_S,
    body_segments,
    capsules,
    compose_grid,
    floor_disc,
    nose_direction,
    ortho_view,
    rotation_z,
    shade,
    threat_geometry,
)
from ..core.fk import world_matrices
from ..core.png import write_png
from ..core.skeleton import PoseChannels
from ..core.threat import Threat
from . import render
from .action_io import write_action
from .analysis import Analysis, analyse

#: Colours (linear RGBA, Workbench object colours; the "Standard" view transform shows them as given).
BLUE = (0.16, 0.36, 0.85, 1.0)        # origination pose (Fig. 2)
YELLOW = (0.95, 0.78, 0.12, 1.0)      # rules' pose before balance (Figs. 2, 5)
ORANGE = (0.95, 0.42, 0.06, 1.0)      # balanced sustained pose (Figs. 2, 4, 5)
THREAT_RED = (0.80, 0.06, 0.06, 0.55)    # see-through: hands and face behind it stay visible
PATH_GREY = (0.30, 0.30, 0.32, 1.0)
NOSE_GREY = (0.12, 0.12, 0.14, 1.0)
SECOND_MATERIAL_SHADE = 0.3                  # a mesh's other materials (face, clothes): a dark shade
FLOOR_GREY = (0.95, 0.95, 0.93, 1.0)
FLOOR_MARGIN_M = 0.3                          # the floor disc reaches this far beyond the feet
POLYGON_GREEN = (0.20, 0.62, 0.30, 1.0)
COM_BLACK = (0.02, 0.02, 0.02, 1.0)
COM_DES_MAGENTA = (0.75, 0.10, 0.65, 1.0)
TEXT_COLOR = (0.02, 0.02, 0.02, 1.0)
WORLD_COLOR = (1.0, 1.0, 1.0)

#: Fig. 4's rows (Section III-C): azimuth (deg, 0 = in front, + = from the character's left), speed (m/s)
#: and size (0..1, :mod:`..core.threat`).
AZIMUTHS_DEG: tuple[float, ...] = (-60.0, -30.0, 0.0, 30.0, 60.0)
SPEEDS_M_S: tuple[float, ...] = (10.0, 17.0, 23.0, 26.0, 30.0)
SIZES: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
#: The camera: azimuth from the character's facing (+ = toward its left) and elevation, degrees.
FIG4_VIEW: tuple[float, float] = (15.0, 18.0)
FIG2_VIEW: tuple[float, float] = (62.0, 22.0)
#: A double-support phase at least this long (s) is a stance: :func:`default_frame` prefers the first one.
STANCE_S: float = 0.25
TEMP_ACTION = "Anticipation Figure Pose"
FIG4_LEGEND = ("Fig. 4: anticipation as the\nthreat changes (Sec. III-C)\n\n"
               "blue: origination pose\n(mocap, both feet planted)\n"
               "orange: sustained pose\n(rules + balance)\n"
               "red: the threat {lead_ms:.0f} ms\nbefore the impact\n\n"
               "rows: position (right to\nleft), speed, size (light to\nheavy, same radius)")
#: Workbench studio light: "paint.sl" lights a floor seen almost edge-on brighter than the default light.
STUDIO_LIGHT = "paint.sl"
SCENE_NAME = "Anticipation Figure"

class FigureError(ValueError):
    """A figure that cannot be made; the message says why (nothing was changed)."""


# --------------------------------------------------------------------------------------------------------
# Posing the armature without touching the user's action
# --------------------------------------------------------------------------------------------------------

@contextmanager
def posed(obj: bpy.types.Object, pose: PoseChannels):
    """Show ``pose`` (F = 1, every bone) on ``obj`` inside the ``with`` block; the user's action is untouched.

    A temporary action holding the pose is assigned (its single key per channel holds on every frame) and
    the depsgraph is updated; on exit the user's action and slot are assigned back exactly and the
    temporary action is deleted, also when the block raises.
    """
    ad = obj.animation_data
    had_ad = ad is not None
    saved_action = ad.action if had_ad else None
    saved_slot = ad.action_slot if had_ad and compat.HAS_SLOTTED_ACTIONS else None
    tmp = write_action(obj, TEMP_ACTION, pose, assign=True)
    try:
        bpy.context.view_layer.update()
        yield obj
    finally:
        ad = obj.animation_data
        if had_ad:
            ad.action = saved_action
            if saved_slot is not None and ad.action_slot != saved_slot:
                ad.action_slot = saved_slot
        elif ad is not None:
            obj.animation_data_clear()
        bpy.data.actions.remove(tmp)
        bpy.context.view_layer.update()


def pose_world_matrices(obj: bpy.types.Object, names: Sequence[str]) -> np.ndarray:
    """(B, 4, 4) world matrices of ``obj``'s evaluated pose bones, in ``names`` order."""
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    bones = ev.pose.bones
    buf = np.empty(len(bones) * 16, dtype=np.float32)
    bones.foreach_get("matrix", buf)
    mats = buf.reshape(-1, 4, 4).transpose(0, 2, 1).astype(float)  # RNA matrices are column-major
    order = {pb.name: i for i, pb in enumerate(bones)}
    return np.array(ev.matrix_world, float) @ mats[[order[n] for n in names]]


def bound_meshes(obj: bpy.types.Object, scene: bpy.types.Scene) -> list[bpy.types.Object]:
    """Renderable meshes of ``scene`` that follow ``obj``'s pose (an Armature modifier on it, or parented)."""
    out = []
    for o in scene.objects:
        if o.type != "MESH" or o.hide_render:
            continue
        deformed = any(m.type == "ARMATURE" and m.object == obj and m.show_render for m in o.modifiers)
        p, parented = o.parent, False
        while p is not None:
            parented = parented or p == obj
            p = p.parent
        if deformed or parented:
            out.append(o)
    return out


# --------------------------------------------------------------------------------------------------------
# Meshes from Blender
# --------------------------------------------------------------------------------------------------------

def mesh_parts(me: bpy.types.Mesh) -> list[tuple[int, np.ndarray, list[tuple[int, ...]]]]:
    """(material index, (V, 3) vertices, faces) of each material of ``me`` that has faces."""
    nv, npoly = len(me.vertices), len(me.polygons)
    co = np.empty(nv * 3)
    me.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3)
    start, total, mat = (np.empty(npoly, np.int32) for _ in range(3))
    me.polygons.foreach_get("loop_start", start)
    me.polygons.foreach_get("loop_total", total)
    me.polygons.foreach_get("material_index", mat)
    loops = np.empty(len(me.loops), np.int32)
    me.loops.foreach_get("vertex_index", loops)
    parts = []
    for m in np.unique(mat):
        sel = np.flatnonzero(mat == m)
        faces = [loops[start[p]:start[p] + total[p]] for p in sel]
        used = np.unique(np.concatenate(faces))
        remap = np.full(nv, -1, np.int64)
        remap[used] = np.arange(len(used))
        parts.append((int(m), co[used], [tuple(remap[f].tolist()) for f in faces]))
    return parts


# --------------------------------------------------------------------------------------------------------
# The figure's own scene
# --------------------------------------------------------------------------------------------------------

class _Stage:
    """A scene of our own for a figure; :meth:`cleanup` removes it and every datablock made for it."""

    def __init__(self, resolution: tuple[int, int]) -> None:
        self.objects: list[bpy.types.Object] = []
        self.data: list = []
        self.collections: list[bpy.types.Collection] = []
        self.scene = bpy.data.scenes.new(SCENE_NAME)
        self.world = bpy.data.worlds.new(SCENE_NAME)
        self.world.color = WORLD_COLOR
        self.scene.world = self.world
        sc = self.scene
        sc.render.engine = render.ENGINE
        sc.render.resolution_x, sc.render.resolution_y = int(resolution[0]), int(resolution[1])
        sc.render.resolution_percentage = 100
        sc.render.film_transparent = False
        sh = sc.display.shading
        sh.light = "STUDIO"
        try:
            sh.studio_light = STUDIO_LIGHT
        except TypeError:  # a Blender without it keeps its default
            pass
        sh.color_type = "OBJECT"
        sh.show_shadows = True
        sh.shadow_intensity = 0.25
        sh.show_cavity = False
        sh.show_object_outline = True
        sh.object_outline_color = (0.05, 0.05, 0.05)
        sc.display.light_direction = (0.35, 0.45, 0.82)
        sc.view_settings.view_transform = "Standard"
        sc.view_settings.look = "None"
        self.overlay_existed = render.OVERLAY_COLLECTION in bpy.data.collections
        self.camera: bpy.types.Object | None = None

    # ---- objects
    def collection(self, name: str) -> bpy.types.Collection:
        coll = bpy.data.collections.new(name)
        self.scene.collection.children.link(coll)
        self.collections.append(coll)
        return coll

    def mesh(self, name: str, verts: np.ndarray, faces: list, color: Sequence[float],
             coll: bpy.types.Collection | None = None, smooth: bool = True) -> bpy.types.Object:
        me = bpy.data.meshes.new(name)
        self.data.append(me)
        me.from_pydata(np.asarray(verts, float).tolist(), [], faces)
        if smooth:
            if hasattr(me, "shade_smooth"):
                me.shade_smooth()
            else:
                me.polygons.foreach_set("use_smooth", [True] * len(me.polygons))
        me.update()
        return self.adopt(bpy.data.objects.new(name, me), color, coll)

    def adopt(self, obj: bpy.types.Object, color: Sequence[float] | None,
              coll: bpy.types.Collection | None = None) -> bpy.types.Object:
        """Put ``obj`` (made for the figure) in ``coll`` of the figure's scene; it is removed at clean-up."""
        if obj not in self.objects:
            self.objects.append(obj)
        if obj.data is not None and obj.data not in self.data:
            self.data.append(obj.data)
        if color is not None:
            obj.color = tuple(color)
        target = coll or self.scene.collection
        for c in list(obj.users_collection):
            if c != target:
                c.objects.unlink(obj)
        if target not in obj.users_collection:
            target.objects.link(obj)
        return obj

    def overlay(self, obj: bpy.types.Object, coll: bpy.types.Collection) -> bpy.types.Object:
        """Take an object made by :mod:`.render` (polygon, marker) out of the shared overlay collection."""
        for slot in getattr(obj.data, "materials", []):
            if slot is not None and slot not in self.data:
                self.data.append(slot)
        shared = bpy.data.collections.get(render.OVERLAY_COLLECTION)
        if shared is not None and shared.name in self.scene.collection.children:
            self.scene.collection.children.unlink(shared)  # so the user's own overlays are never drawn here
        return self.adopt(obj, None, coll)

    def text(self, name: str, body: str, size: float, coll: bpy.types.Collection) -> bpy.types.Object:
        cu = bpy.data.curves.new(name, "FONT")
        self.data.append(cu)
        cu.body = body
        cu.size = size
        cu.align_x = "CENTER"
        cu.align_y = "TOP"
        return self.adopt(bpy.data.objects.new(name, cu), TEXT_COLOR, coll)

    def snapshot(self, src: bpy.types.Object, name: str, color: Sequence[float],
                 coll: bpy.types.Collection) -> list[bpy.types.Object]:
        """Copies of ``src``'s evaluated mesh (as posed now) in world coordinates, one object per material
        slot: the first slot in ``color``, the others (a face, clothes) in a dark shade of it."""
        dg = bpy.context.evaluated_depsgraph_get()
        ev = src.evaluated_get(dg)
        me = bpy.data.meshes.new_from_object(ev, preserve_all_data_layers=False, depsgraph=dg)
        try:
            me.transform(ev.matrix_world)
            parts = mesh_parts(me)
        finally:
            bpy.data.meshes.remove(me)
        out = []
        for slot, verts, faces in parts:
            c = color if slot == 0 else shade(color, SECOND_MATERIAL_SHADE)
            out.append(self.mesh(f"{name} {slot}", verts, faces, c, coll))
        return out

    # ---- camera
    def set_camera(self, forward: np.ndarray, points: np.ndarray, mpu: float, caption_frac: float,
                   margin: float = 0.06) -> float:
        """An orthographic camera looking along ``forward`` that frames ``points`` (world units,
        :func:`..core.figure_geometry.ortho_view`); returns the ortho scale."""
        aspect = self.scene.render.resolution_x / self.scene.render.resolution_y
        view = ortho_view(forward, points, aspect, mpu, caption_frac, margin)
        cam_data = bpy.data.cameras.new(SCENE_NAME)
        self.data.append(cam_data)
        cam_data.type = "ORTHO"
        cam_data.sensor_fit = "VERTICAL"
        cam_data.ortho_scale = view.scale
        cam_data.clip_start = 0.01 / mpu
        cam_data.clip_end = view.clip_end
        cam = bpy.data.objects.new(SCENE_NAME + " Camera", cam_data)
        self.adopt(cam, None)
        from mathutils import Matrix

        cam.matrix_world = Matrix(view.matrix.tolist())
        self.scene.camera = cam
        self.camera = cam
        self.cam_dist = view.distance
        self.scale = view.scale
        return view.scale

    def caption(self, name: str, body: str, coll: bpy.types.Collection, frac: float) -> bpy.types.Object:
        """A caption centred at the top of the image (parented to the camera, in front of everything)."""
        size = frac * self.scale
        obj = self.text(name, body, size * 0.72, coll)
        obj.parent = self.camera
        obj.location = (0.0, 0.5 * self.scale - 0.25 * size, -0.5 * self.cam_dist)
        return obj

    def legend(self, name: str, body: str, coll: bpy.types.Collection, frac: float) -> bpy.types.Object:
        """Lines of text from the top left corner of the image (parented to the camera)."""
        size = frac * self.scale
        obj = self.text(name, body, size, coll)
        obj.data.align_x = "LEFT"
        obj.parent = self.camera
        aspect = self.scene.render.resolution_x / self.scene.render.resolution_y
        obj.location = (-0.5 * self.scale * aspect + 0.6 * size, 0.5 * self.scale - 0.6 * size,
                        -0.5 * self.cam_dist)
        return obj

    # ---- clean-up
    def cleanup(self) -> None:
        for obj in reversed(self.objects):
            try:
                bpy.data.objects.remove(obj, do_unlink=True)
            except ReferenceError:
                pass
        for coll in self.collections:
            try:
                bpy.data.collections.remove(coll)
            except ReferenceError:
                pass
        for d in self.data:
            try:
                if isinstance(d, bpy.types.Mesh):
                    bpy.data.meshes.remove(d)
                elif isinstance(d, bpy.types.Curve):
                    bpy.data.curves.remove(d)
                elif isinstance(d, bpy.types.Camera):
                    bpy.data.cameras.remove(d)
                elif isinstance(d, bpy.types.Material):
                    bpy.data.materials.remove(d)
            except ReferenceError:
                pass
        try:
            bpy.data.scenes.remove(self.scene)
        except ReferenceError:
            pass
        try:
            bpy.data.worlds.remove(self.world)
        except ReferenceError:
            pass
        shared = bpy.data.collections.get(render.OVERLAY_COLLECTION)
        if shared is not None and not self.overlay_existed and not shared.objects and not shared.children:
            bpy.data.collections.remove(shared)


# --------------------------------------------------------------------------------------------------------
# Threats for the figures
# --------------------------------------------------------------------------------------------------------

@dataclass
class FigureThreat:
    """The threat a figure starts from, on the frame it strikes (world units; Section III-A)."""

    threat: Threat
    pivot: np.ndarray            # the body point it is aimed at (rotations of the position row go about it)
    facing: np.ndarray
    left: np.ndarray
    frame: float
    source: str                  # the threat Empty's name, or a description of the default threat
    notes: list[str] = field(default_factory=list)


def default_frame(analysis: Analysis, stance_s: float = STANCE_S) -> tuple[float, str | None]:
    """A frame with both feet planted (Section III-B), from ``analysis.support.planted``.

    The middle of the first double-support phase that lasts at least ``stance_s`` (a stance, not the
    brief double support of a walk), else of the longest one; a look-ahead is kept after it.  Falls back
    to the clip's middle frame (with a note) when the feet are never planted together.
    """
    frames = analysis.data.frames
    la = lookahead_frames(analysis.fps)
    both = analysis.support.planted["l"] & analysis.support.planted["r"]
    both[max(1, len(both) - la):] = False
    if not both.any():
        mid = float(frames[len(frames) // 2])
        return mid, f"no frame of the clip has both feet planted: using frame {mid:g}"
    m = np.concatenate([[False], both, [False]]).astype(int)
    d = np.flatnonzero(np.diff(m))
    starts, ends = d[::2], d[1::2]
    long_enough = np.flatnonzero(ends - starts >= stance_s * analysis.fps)
    k = int(long_enough[0]) if len(long_enough) else int(np.argmax(ends - starts))
    return float(frames[(starts[k] + ends[k] - 1) // 2]), None


def _frame_index(analysis: Analysis, frame: float) -> int:
    frames = analysis.data.frames
    if not frames[0] - 0.5 <= frame <= frames[-1] + 0.5:
        raise FigureError(f"frame {frame:g} is outside the action {analysis.data.action.name!r} "
                          f"(frames {frames[0]:g}-{frames[-1]:g})")
    return int(np.argmin(np.abs(frames - frame)))


def figure_threat(analysis: Analysis, scene: bpy.types.Scene, frame: float | None = None,
                  threat_obj: bpy.types.Object | None = None) -> FigureThreat:
    """The threat the figures vary: the threat Empty's (its impact frame unless ``frame`` is given), else a
    volleyball at 25 m/s aimed at the head from straight in front (:func:`..core.threat.aim_direction`
    relative to the character's frame, Section III-B) on ``frame`` (default: :func:`default_frame`)."""
    from .threat_object import rig_analysis, target_point

    model = analysis.model
    mpu = model.metres_per_unit
    notes: list[str] = []
    if threat_obj is not None:
        from .poses import checked_threat

        threat, warnings = checked_threat(threat_obj, scene)
        notes += warnings
        threat.metres_per_unit = mpu
        region = threat.target_region
        source = threat_obj.name
        if frame is not None and int(round(frame)) != threat.impact_frame:
            threat = _moved_to_frame(analysis, scene, threat, frame)
            source += f" (moved to frame {frame:g})"
        fi = _frame_index(analysis, threat.impact_frame)
    else:
        if frame is None:
            frame, note = default_frame(analysis)
            if note:
                notes.append(note)
        fi = _frame_index(analysis, frame)
        region = "head"
        threat = None
        source = "a volleyball at 25 m/s aimed at the head from in front"
    facing, left = model.frame(analysis.world[fi:fi + 1])
    facing, left = facing[0], left[0]
    frame_value = float(analysis.data.frames[fi])
    pivot, _ = target_point(rig_analysis(analysis.obj, scene), int(round(frame_value)), region)
    pivot = np.asarray(pivot, float)
    if threat is None:
        d = core_threat.aim_direction(0.0, 0.0, facing, left)
        p = core_threat.PRESETS["volleyball"]
        threat = Threat(collision_point=pivot + d * core_threat.DEFAULT_AIM_DISTANCE / mpu, direction=-d,
                        speed=core_threat.DEFAULT_SPEED, radius=p.radius, mass=p.mass, size=p.size,
                        impact_frame=int(round(frame_value)), metres_per_unit=mpu)
    return FigureThreat(threat=threat, pivot=pivot, facing=facing, left=left, frame=frame_value,
                        source=source, notes=notes)


def _character_basis(analysis: Analysis, fi: int) -> np.ndarray:
    """(3, 3) columns: the character's facing, left and up on frame index ``fi`` (Section III-B)."""
    facing, left = analysis.model.frame(analysis.world[fi:fi + 1])
    return np.column_stack([facing[0], left[0], [0.0, 0.0, 1.0]])


def _moved_to_frame(analysis: Analysis, scene: bpy.types.Scene, t: Threat, frame: float) -> Threat:
    """``t`` struck on ``frame`` instead: the same place and direction relative to the character's target
    point and frame (facing, left, up) as on its own impact frame."""
    from .threat_object import rig_analysis, target_point

    old, new = _frame_index(analysis, t.impact_frame), _frame_index(analysis, frame)
    frames = analysis.data.frames
    p_old, _ = target_point(rig_analysis(analysis.obj, scene), int(round(frames[old])), t.target_region)
    p_new, _ = target_point(rig_analysis(analysis.obj, scene), int(round(frames[new])), t.target_region)
    m = _character_basis(analysis, new) @ _character_basis(analysis, old).T
    return replace(t, collision_point=np.asarray(p_new) + m @ (t.collision_point - np.asarray(p_old)),
                   direction=m @ t.direction, impact_frame=int(round(frames[new])))


def at_azimuth(ft: FigureThreat, azimuth_deg: float) -> Threat:
    """The figure's threat moved about the vertical through its target to ``azimuth_deg`` (Section III-A).

    Its elevation, distance and any miss of the target are kept; only where it comes from turns.
    """
    t = ft.threat
    az0, _ = core_threat.aim_angles(-np.asarray(t.direction), ft.facing, ft.left)
    rot = rotation_z(azimuth_deg - az0)
    return replace(t, collision_point=ft.pivot + rot @ (t.collision_point - ft.pivot),
                   direction=rot @ t.direction)


def with_size(t: Threat, size: float) -> Threat:
    """``t`` with size ``size`` and the mass it stands for (:mod:`..core.threat`: size is log mass, from
    the beach ball's 0.1 kg to the medicine ball's 4 kg); the radius is kept, so a row of these varies
    only how threatening the ball is (Section III-C: turn, recoil and block grow with it), and the ball
    drawn stays the same instead of shrinking from the large, light beach ball to the small baseball."""
    return replace(t, size=float(size), mass=core_threat.mass_from_size(size))


# --------------------------------------------------------------------------------------------------------
# Cells and rendering
# --------------------------------------------------------------------------------------------------------

@dataclass
class Cell:
    """One picture of a figure: a pose (F = 1) in a colour, with an optional threat, COM and polygon."""

    caption: str
    pose: PoseChannels
    color: tuple[float, float, float, float]
    threat: Threat | None = None
    com: np.ndarray | None = None           # (3,) world: drawn projected on the floor
    com_des: np.ndarray | None = None
    polygon: np.ndarray | None = None       # (N, 2) world XY
    info: dict = field(default_factory=dict)


def _cell_geometry(stage: _Stage, model, obj: bpy.types.Object, meshes: list, cell: Cell, i: int,
                   coll: bpy.types.Collection, nose_local: np.ndarray, ground: float) -> list[np.ndarray]:
    """Build cell ``i``'s objects; returns the world points the camera must frame."""
    mpu = model.metres_per_unit
    frame_pts = []
    with posed(obj, cell.pose):
        world = pose_world_matrices(obj, model.skeleton.names)
        if meshes:
            for m in meshes:
                for part in stage.snapshot(m, f"Fig {i} {m.name}", cell.color, coll):
                    co = np.empty(len(part.data.vertices) * 3)
                    part.data.vertices.foreach_get("co", co)
                    frame_pts.append(co.reshape(-1, 3)[::7])
        else:
            a, b, r, nose = body_segments(model, world, nose_local)
            verts, faces = capsules(a, b, r)
            stage.mesh(f"Fig {i} Body", verts, faces, cell.color, coll)
            frame_pts.append(verts[::5])
            if nose is not None:
                nv, nf = capsules(*(np.atleast_2d(x) for x in nose[:2]), np.array([nose[2]]))
                stage.mesh(f"Fig {i} Nose", nv, nf, NOSE_GREY, coll)
    if cell.threat is not None:
        centre, radius, tail = threat_geometry(cell.threat)
        sv, sf = capsules(centre[None], centre[None], np.array([radius]))
        stage.mesh(f"Fig {i} Threat", sv, sf, THREAT_RED, coll)
        lv, lf = capsules(centre[None], tail[None], np.array([0.006 / mpu]))
        stage.mesh(f"Fig {i} Path", lv, lf, PATH_GREY, coll)
        frame_pts.append(sv)
    z = ground + 0.003 / mpu
    if cell.polygon is not None and len(cell.polygon) >= 3:
        stage.overlay(render.make_polygon_object(f"Fig {i} Support", cell.polygon, z, POLYGON_GREEN,
                                                 scene=stage.scene), coll)
    if cell.com is not None:
        p = np.array([cell.com[0], cell.com[1], z + 0.002 / mpu])
        stage.overlay(render.make_marker_object(f"Fig {i} COM", p, 0.06 / mpu, COM_BLACK, "CROSS",
                                                scene=stage.scene), coll)
    if cell.com_des is not None:
        p = np.array([cell.com_des[0], cell.com_des[1], z + 0.002 / mpu])
        stage.overlay(render.make_marker_object(f"Fig {i} COM_des", p, 0.025 / mpu, COM_DES_MAGENTA,
                                                "SPHERE", scene=stage.scene), coll)
    return frame_pts


def render_cells(obj: bpy.types.Object, scene: bpy.types.Scene, analysis: Analysis, cells: Sequence[Cell],
                 resolution: tuple[int, int], view: tuple[float, float], facing: np.ndarray,
                 left: np.ndarray, caption_frac: float = 0.085,
                 legend: str | None = None) -> list[np.ndarray]:
    """Render each cell with Workbench from one shared camera; (H, W, 3) uint8 images, in order.

    ``view``: camera azimuth from ``facing`` (+ = the character's left) and elevation, degrees.  The camera
    frames every cell's character and threat at the same scale, so the cells compare directly.  With
    ``legend`` (lines of text) one more image, of that text alone, is returned last.
    """
    model = analysis.model
    mpu = model.metres_per_unit
    ground = float(analysis.support.ground)
    meshes = bound_meshes(obj, scene)
    stage = _Stage(resolution)
    try:
        floor_coll = stage.collection("Fig Floor")
        colls = [stage.collection(f"Fig Cell {i}") for i in range(len(cells) + (legend is not None))]
        nose_local = nose_direction(model, world_matrices(model.skeleton, cells[0].pose)[0])
        pts = []
        for i, cell in enumerate(cells):
            pts += _cell_geometry(stage, model, obj, meshes, cell, i, colls[i], nose_local, ground)
        pts = np.concatenate(pts)
        w0 = world_matrices(model.skeleton, cells[0].pose)
        feet = np.concatenate([v for v in model.foot_points(w0).values()], axis=1)[0]
        centre = np.array([*feet[:, :2].mean(axis=0), ground])
        radius = float(np.max(np.linalg.norm(feet[:, :2] - centre[:2], axis=1))) + FLOOR_MARGIN_M / mpu
        fv, fq = floor_disc(centre, radius, ground)
        stage.mesh("Fig Floor", fv, fq, FLOOR_GREY, floor_coll, smooth=False)
        pts = np.concatenate([pts, fv])
        az, el = view
        from_dir = core_threat.aim_direction(az, el, facing, left)
        stage.set_camera(-from_dir, pts, mpu, caption_frac)
        for i, cell in enumerate(cells):
            stage.caption(f"Fig {i} Caption", cell.caption, colls[i], caption_frac)
        if legend is not None:
            stage.legend("Fig Legend", legend, colls[-1], caption_frac * 0.62)

        def show(f: int) -> None:
            for k, c in enumerate(colls):
                c.hide_render = k != f
            floor_coll.hide_render = f >= len(cells)

        with tempfile.TemporaryDirectory(prefix="anticipation_fig_") as tmp:
            paths = render.render_frames(stage.scene, range(len(colls)), tmp, "cell", resolution,
                                         before_frame=show)
            return [render.read_png(p)[..., :3] for p in paths]
    finally:
        stage.cleanup()


# --------------------------------------------------------------------------------------------------------
# Fig. 4
# --------------------------------------------------------------------------------------------------------

@dataclass
class Figure4:
    """What :func:`render_figure4` made."""

    path: Path
    size: tuple[int, int]                  # (width, height) of the PNG
    cell: tuple[int, int]
    frame: float
    source: str
    rows: dict[str, list[dict]]            # row name -> per cell: parameter, controls after balance, ...
    solve_s: float
    render_s: float
    notes: list[str]


def _solve(analysis: Analysis, t: Threat) -> AnticipationPoses:
    return anticipate(analysis.model, analysis.data.pose, analysis.world, analysis.fps, t,
                      analysis.support.planted, analysis.support.ground)


def _az_caption(az: float) -> str:
    if abs(az) < 1e-6:
        return "from the front"
    return f"from the {'left' if az > 0 else 'right'} {abs(az):.0f}\u00b0"


def render_figure4(obj: bpy.types.Object, scene: bpy.types.Scene, out_path: str | Path,
                   cell: tuple[int, int] = (240, 300), frame: float | None = None,
                   threat_obj: bpy.types.Object | None = None, analysis: Analysis | None = None,
                   azimuths: Sequence[float] = AZIMUTHS_DEG, speeds: Sequence[float] = SPEEDS_M_S,
                   sizes: Sequence[float] = SIZES) -> Figure4:
    """Render the paper's Fig. 4 (Section III-C) for ``obj``'s motion to ``out_path`` (PNG).

    Left: the origination pose (Section III-B, both feet planted).  Right, one row per threat parameter:
    position from the character's right to its left (``azimuths``), speed from slow to fast (``speeds``),
    size from small to large (``sizes``), the others held at the figure's threat (:func:`figure_threat`).
    Each cell is the balanced sustained pose (Section IV) with its threat drawn :data:`LEAD_S` before the
    impact.  ``cell`` is one picture's (width, height) in pixels.  Nothing of the user's is changed.
    """
    t0 = time.perf_counter()
    analysis = analysis or analyse(obj, scene)
    ft = figure_threat(analysis, scene, frame, threat_obj)
    base = ft.threat
    rows: dict[str, list[tuple[str, Threat, float]]] = {
        "position": [(_az_caption(a), at_azimuth(ft, a), a) for a in azimuths],
        "speed": [(f"{s:g} m/s", replace(base, speed=float(s)), s) for s in speeds],
        "size": [(f"size {z:g} ({core_threat.mass_from_size(z):.2g} kg)", with_size(base, z), z)
                 for z in sizes],
    }
    cells: list[Cell] = []
    info: dict[str, list[dict]] = {}
    origination = None
    for name, entries in rows.items():
        info[name] = []
        for caption, t, value in entries:
            poses = _solve(analysis, t)
            if origination is None:
                origination = poses.origination
            s = poses.sustained
            cells.append(Cell(caption, s.pose, ORANGE, threat=t))
            info[name].append({"value": float(value), "controls_after": s.controls_after,
                               "iterations": s.balance.iterations, "margin_after_m": s.margin_after_m,
                               "blocking": s.blocking})
    assert origination is not None
    all_cells = [Cell(f"origination, frame {ft.frame:g}", origination, BLUE)] + cells
    t1 = time.perf_counter()
    legend = FIG4_LEGEND.format(lead_ms=LEAD_S * 1000)
    tiles = render_cells(obj, scene, analysis, all_cells, cell, FIG4_VIEW, ft.facing, ft.left, legend=legend)
    t2 = time.perf_counter()
    grid: dict[tuple[int, int], np.ndarray] = {(1, 0): tiles[0], (0, 0): tiles[-1]}
    k = 1
    for r, entries in enumerate(rows.values()):
        for c in range(len(entries)):
            grid[(r, 1 + c)] = tiles[k]
            k += 1
    img = compose_grid(grid)
    path = write_png(out_path, img)
    return Figure4(path=path, size=(img.shape[1], img.shape[0]), cell=tuple(cell), frame=ft.frame,
                   source=ft.source, rows=info, solve_s=t1 - t0, render_s=t2 - t1,
                   notes=analysis.warnings + ft.notes)


# --------------------------------------------------------------------------------------------------------
# Figs. 2 and 5
# --------------------------------------------------------------------------------------------------------

def balance_cells(analysis: Analysis, poses: AnticipationPoses, threat: Threat) -> list[Cell]:
    """Origination (blue), rules' pose (yellow) and sustained pose (orange) with COM and support polygon."""
    model = analysis.model
    s = poses.sustained
    w0 = world_matrices(model.skeleton, poses.origination)
    com0 = model.com(w0)[0]
    mm = model.metres_per_unit * 100
    return [
        Cell("origination", poses.origination, BLUE, com=com0, polygon=s.polygon),
        Cell(f"rules, margin {s.margin_before_m * 100:+.1f} cm", s.rules_pose, YELLOW, threat=threat,
             com=s.com_before, polygon=s.polygon, info={"margin_cm": s.margin_before_m * 100}),
        Cell(f"balanced, margin {s.margin_after_m * 100:+.1f} cm", s.pose, ORANGE, threat=threat,
             com=s.com_after, com_des=s.com_des, polygon=s.polygon,
             info={"margin_cm": s.margin_after_m * 100, "com_shift_cm":
                   float(np.linalg.norm((s.com_after - s.com_before)[:2]) * mm)}),
    ]


def render_balance_figure(obj: bpy.types.Object, scene: bpy.types.Scene, out_path: str | Path,
                          cell: tuple[int, int] = (320, 400), frame: float | None = None,
                          threat_obj: bpy.types.Object | None = None, threat: Threat | None = None,
                          analysis: Analysis | None = None,
                          view: tuple[float, float] = FIG2_VIEW) -> Path:
    """A Fig. 2 / Fig. 5-like strip (Section IV): origination (blue), rules before balance (yellow) and the
    balanced sustained pose (orange), each with the support polygon (green), the ground-projected COM
    (black cross) and, on the last, COM_des (magenta).  ``threat`` (world units) overrides the figure's
    threat (:func:`figure_threat`).  Returns the PNG's path."""
    analysis = analysis or analyse(obj, scene)
    ft = figure_threat(analysis, scene, frame, threat_obj)
    t = threat if threat is not None else ft.threat
    poses = _solve(analysis, t)
    cells = balance_cells(analysis, poses, t)
    tiles = render_cells(obj, scene, analysis, cells, cell, view, ft.facing, ft.left)
    img = compose_grid({(0, c): tile for c, tile in enumerate(tiles)}, split_after=None)
    return write_png(out_path, img)


# --------------------------------------------------------------------------------------------------------
# Bone speeds (issue 11's speed budget, measured as the ``check`` command measures it)
# --------------------------------------------------------------------------------------------------------

@dataclass
class BoneSpeeds:
    """Each bone's angular speed (deg/s) on each frame of a bake result and of its capture.

    ``result`` and ``capture`` are (F, B) on ``frames`` (F,), each the speed over the interval ending on
    that frame (the first is NaN); ``bound`` is the speed budget (the larger of
    :data:`..core.quality.BONE_SPEED_FACTOR` x the capture's fastest bone over [recognize, return] and
    :data:`..core.quality.BONE_SPEED_MIN_DEG_S`); ``phases`` the threat's marker frames.
    """

    frames: np.ndarray
    names: list[str]
    result: np.ndarray
    capture: np.ndarray
    bound: float
    phases: dict[str, float]
    check: dict


def bone_speed_series(result: bpy.types.Action, scene: bpy.types.Scene, pad_s: float = 0.25) -> BoneSpeeds:
    """The angular speed of every bone of ``result`` and of its capture, frame by frame, from ``pad_s``
    before the threat's recognition to ``pad_s`` after its return.

    Read and measured by the ``check`` instrument itself (:class:`.check.Capture`,
    :func:`.check.read_motion`, :func:`..core.quality.local_rotations` and
    :func:`..core.quality.angular_velocity`: each bone's rotation relative to its parent, as Blender
    evaluates it); the peak and bound are :func:`.check.check_result`'s.  The armature's action and the
    scene's frame are restored.
    """
    from ..core import quality
    from . import check

    rep = check.check_result(result, scene)
    arm = check.result_armature(result)
    capture = check.Capture(arm, check.result_source(result), str(result.get(check.SOURCE_SLOT, "")), scene)
    fps = scene.render.fps / scene.render.fps_base
    phases = dict(rep["phases"])
    for name in ("contact", "release"):
        m = scene.timeline_markers.get(f"{rep['threat']}:{name}")
        if m is not None:
            phases[name] = float(m.frame)
    pad = int(math.ceil(pad_s * fps))
    frames = capture.frames
    lo = int(np.searchsorted(frames, phases["recognize"] - pad - 1e-6))
    hi = int(np.searchsorted(frames, phases["return"] + pad + 1e-6))
    with check._Restore(arm, scene):
        compat.assign_action(arm, result, None)
        pts, mats, _ = check.read_motion(arm, scene, frames[lo:hi])
    res = capture.motion_of(pts, mats, frames[lo:hi])

    def speeds(rot: np.ndarray) -> np.ndarray:
        out = np.full(rot.shape[:2], np.nan)
        out[1:] = np.linalg.norm(quality.angular_velocity(rot, fps), axis=-1)
        return out

    fig = rep["figures"]["bone_speed"]
    return BoneSpeeds(frames=frames[lo:hi], names=list(capture.names), result=speeds(res.rot),
                      capture=speeds(capture.motion.rot[lo:hi]), bound=float(fig["bound"]), phases=phases,
                      check=rep)


__all__ = [
    "BoneSpeeds", "Cell", "Figure4", "FigureError", "FigureThreat", "at_azimuth", "balance_cells",
    "bone_speed_series", "bound_meshes", "default_frame", "figure_threat", "mesh_parts",
    "pose_world_matrices", "posed", "render_balance_figure", "render_cells", "render_figure4", "with_size",
]
