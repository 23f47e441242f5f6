"""Headless Workbench renders for the demo and the paper's figures (Figs. 2, 4 and 5).

Works with the ``bpy`` module in background mode (no GPU: EGL warnings are printed and are harmless).
Overlays (the support polygon, the ground-projected COM, a threat's path) are ordinary mesh objects in a
collection of their own, "Anticipation Overlays", each with its own object colour, rendered with
Workbench's object-colour shading; :func:`clear_overlays` removes them and their data again.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import bpy
import numpy as np

from ..core.figure_geometry import cross_bars, polygon_face, side_by_side, uv_sphere
from ..core.png import write_png

OVERLAY_COLLECTION = "Anticipation Overlays"
#: Custom property marking every datablock an overlay created, so clean-up never touches the user's data.
_TAG = "anticipation_overlay"


# --------------------------------------------------------------------------------------------------------
# Overlay objects
# --------------------------------------------------------------------------------------------------------

def overlay_collection(scene: bpy.types.Scene | None = None) -> bpy.types.Collection:
    """The "Anticipation Overlays" collection, created and linked to ``scene`` if needed."""
    scene = scene or bpy.context.scene
    coll = bpy.data.collections.get(OVERLAY_COLLECTION)
    if coll is None:
        coll = bpy.data.collections.new(OVERLAY_COLLECTION)
        coll[_TAG] = True
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def _rgba(color: Sequence[float]) -> tuple[float, float, float, float]:
    c = tuple(float(x) for x in color)
    if len(c) == 3:
        c += (1.0,)
    if len(c) != 4:
        raise ValueError(f"a colour needs 3 or 4 components, not {len(c)}")
    return c  # type: ignore[return-value]


def _overlay_object(name: str, mesh: bpy.types.Mesh, color: Sequence[float],
                    scene: bpy.types.Scene | None) -> bpy.types.Object:
    rgba = _rgba(color)
    old = bpy.data.objects.get(name)
    if old is not None and old.get(_TAG):  # re-making an overlay replaces it
        _remove_object(old)
    mat = bpy.data.materials.new(name)
    mat.diffuse_color = rgba
    mat[_TAG] = True
    mesh.materials.append(mat)
    mesh[_TAG] = True
    obj = bpy.data.objects.new(name, mesh)
    obj.color = rgba
    obj[_TAG] = True
    obj.show_in_front = True
    overlay_collection(scene).objects.link(obj)
    return obj


def make_polygon_object(name: str, xy_points: np.ndarray | Sequence[Sequence[float]], z: float,
                        color: Sequence[float], scene: bpy.types.Scene | None = None) -> bpy.types.Object:
    """A flat filled polygon at height ``z`` (world units), e.g. the support polygon (Section IV, Fig. 5).

    ``xy_points``: (N, 2) the polygon's corners in order (a convex hull's vertices; N >= 3).  Pass ``z`` a
    little above the ground (a few mm) so the floor does not hide it.  The fill is a triangle fan, which is
    exact for convex polygons.
    """
    verts, faces = polygon_face(xy_points, z, f"polygon {name!r}")
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(verts, [], faces)
    mesh.update()
    return _overlay_object(name, mesh, color, scene)


def make_marker_object(name: str, location: Sequence[float], radius: float, color: Sequence[float],
                       shape: str = "SPHERE", scene: bpy.types.Scene | None = None) -> bpy.types.Object:
    """A small marker at ``location`` (world), e.g. the ground-projected COM (Section IV, Fig. 2).

    ``shape``: "SPHERE" (a UV sphere of ``radius``) or "CROSS" (three bars of half-length ``radius``).
    """
    loc = np.asarray(location, dtype=float)
    if loc.shape != (3,) or not np.isfinite(loc).all() or not radius > 0:
        raise ValueError(f"marker {name!r} needs a finite 3D location and a positive radius")
    if shape == "SPHERE":
        verts, faces = uv_sphere(radius)
    elif shape == "CROSS":
        verts, faces = cross_bars(radius, radius * 0.25)
    else:
        raise ValueError(f"unknown marker shape {shape!r} (SPHERE or CROSS)")
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(verts, [], faces)
    if shape == "SPHERE":
        if hasattr(mesh, "shade_smooth"):
            mesh.shade_smooth()
        else:
            mesh.polygons.foreach_set("use_smooth", [True] * len(mesh.polygons))
    mesh.update()
    obj = _overlay_object(name, mesh, color, scene)
    obj.location = tuple(loc)
    return obj


def make_caption_object(name: str, body: str, color: Sequence[float], scene: bpy.types.Scene,
                        height_frac: float = 0.055, top_frac: float = 0.03) -> bpy.types.Object:
    """A line of text centred at the top of ``scene``'s camera view, ``height_frac`` of the image high.

    The text is parented to the camera just beyond its near clip plane, so it is drawn in front of
    everything and stays in place when the camera moves.  It is placed for the scene's current resolution
    (make it after setting the render size, e.g. in :func:`render_frames`' ``before_frame``).  ValueError
    if the scene has no camera.
    """
    cam = scene.camera
    if cam is None:
        raise ValueError(f"scene {scene.name!r} has no camera to put a caption in front of")
    frame = np.array([tuple(v) for v in cam.data.view_frame(scene=scene)], float)
    depth = max(cam.data.clip_start * 4.0, 1e-3)
    if cam.data.type != "ORTHO":
        frame *= depth / abs(frame[0, 2])
    top, bottom = frame[:, 1].max(), frame[:, 1].min()
    size = height_frac * (top - bottom)
    cu = bpy.data.curves.new(name, "FONT")
    cu.body = body
    cu.size = size
    cu.align_x = "CENTER"
    cu.align_y = "TOP"
    cu[_TAG] = True
    mat = bpy.data.materials.new(name)
    mat.diffuse_color = _rgba(color)
    mat[_TAG] = True
    cu.materials.append(mat)
    obj = bpy.data.objects.new(name, cu)
    obj.color = _rgba(color)
    obj[_TAG] = True
    overlay_collection(scene).objects.link(obj)
    obj.parent = cam
    obj.location = (float(frame[:, 0].mean()), float(top - top_frac * (top - bottom)), -depth)
    return obj


def _remove_object(obj: bpy.types.Object) -> None:
    mesh = obj.data if obj.type in ("MESH", "FONT") else None
    mats = [m for m in (mesh.materials if mesh else []) if m is not None and m.get(_TAG)]
    bpy.data.objects.remove(obj, do_unlink=True)
    if mesh is not None and mesh.users == 0:
        (bpy.data.meshes if isinstance(mesh, bpy.types.Mesh) else bpy.data.curves).remove(mesh)
    for m in mats:
        if m.users == 0:
            bpy.data.materials.remove(m)


def clear_overlays() -> int:
    """Remove every overlay object (and its mesh and material) and the overlay collection; returns a count."""
    coll = bpy.data.collections.get(OVERLAY_COLLECTION)
    objs = [o for o in bpy.data.objects if o.get(_TAG)]
    for obj in objs:
        _remove_object(obj)
    if coll is not None and coll.get(_TAG) and not coll.objects:
        bpy.data.collections.remove(coll)
    return len(objs)


# --------------------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------------------

ENGINE = "BLENDER_WORKBENCH"


def render_frames(scene: bpy.types.Scene, frames: Iterable[int], out_dir: str | Path, prefix: str,
                  resolution: tuple[int, int] = (640, 480),
                  before_frame: Callable[[int], None] | None = None) -> list[Path]:
    """Render ``frames`` of ``scene`` with Workbench to ``out_dir/<prefix>_<frame:04d>.png``.

    Object colours are used (each overlay keeps its own colour) with the "Standard" view transform so the
    colours in the PNG are the objects' colours shaded by the studio light.  ``before_frame(f)`` runs after
    the frame is set and before it renders (to rebuild per-frame overlays).  The scene's render settings
    and current frame are restored afterwards.  Raises ValueError if the scene has no camera.
    """
    if scene.camera is None:
        raise ValueError(f"scene {scene.name!r} has no camera to render from")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    r, shading = scene.render, scene.display.shading
    saved = {
        "engine": r.engine, "rx": r.resolution_x, "ry": r.resolution_y, "pct": r.resolution_percentage,
        "path": r.filepath, "fmt": r.image_settings.file_format, "mode": r.image_settings.color_mode,
        "color_type": shading.color_type, "light": shading.light,
        "view": scene.view_settings.view_transform, "look": scene.view_settings.look,
        "frame": scene.frame_current,
    }
    paths: list[Path] = []
    try:
        r.engine = ENGINE
        r.resolution_x, r.resolution_y = int(resolution[0]), int(resolution[1])
        r.resolution_percentage = 100
        r.image_settings.file_format = "PNG"
        r.image_settings.color_mode = "RGB"
        shading.color_type = "OBJECT"
        if shading.light not in ("STUDIO", "MATCAP"):
            shading.light = "STUDIO"
        scene.view_settings.view_transform = "Standard"
        scene.view_settings.look = "None"
        for f in frames:
            scene.frame_set(int(f))
            if before_frame is not None:
                before_frame(int(f))
            path = out / f"{prefix}_{int(f):04d}.png"
            r.filepath = str(path)
            bpy.ops.render.render(write_still=True, scene=scene.name)
            if not path.exists():
                raise RuntimeError(f"Workbench did not write {path}")
            paths.append(path)
    finally:
        r.engine = saved["engine"]
        r.resolution_x, r.resolution_y, r.resolution_percentage = saved["rx"], saved["ry"], saved["pct"]
        r.filepath = saved["path"]
        r.image_settings.file_format = saved["fmt"]
        r.image_settings.color_mode = saved["mode"]
        shading.color_type, shading.light = saved["color_type"], saved["light"]
        scene.view_settings.view_transform, scene.view_settings.look = saved["view"], saved["look"]
        scene.frame_set(saved["frame"])
    return paths


# --------------------------------------------------------------------------------------------------------
# PNG reading and strips
# --------------------------------------------------------------------------------------------------------

def read_png(path: str | Path) -> np.ndarray:
    """(H, W, 4) uint8 RGBA of a PNG, top row first, read with Blender's image API (no colour conversion)."""
    img = bpy.data.images.load(str(path), check_existing=False)
    try:
        w, h = img.size
        px = np.empty(w * h * 4, dtype=np.float32)
        img.pixels.foreach_get(px)
    finally:
        bpy.data.images.remove(img)
    rgba = np.round(px.reshape(h, w, 4) * 255.0).clip(0, 255).astype(np.uint8)
    return rgba[::-1]  # Blender stores the bottom row first


def compose_strip(images: Sequence[str | Path], out_path: str | Path, gap: int = 4,
                  background: Sequence[int] = (255, 255, 255)) -> Path:
    """Paste PNGs side by side (top-aligned, ``gap`` pixels apart) into one PNG strip; returns its path."""
    if not images:
        raise ValueError("compose_strip needs at least one image")
    return write_png(out_path, side_by_side([read_png(p) for p in images], gap, background))
