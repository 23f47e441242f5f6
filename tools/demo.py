"""`make demo`: the main job on the embedded sample scene.

1. Map the sample's rig onto the paper's roles and print the role map, the scale, the COM support
   margins and the planted feet (Sections III-B, IV).
2. Render a few frames with the ground-projected COM and the support polygon drawn (Figs. 2 and 5).
3. Bake an anticipation of a volleyball at the head (Sections III to V), save ``out/demo.blend`` and
   render a filmstrip like the paper's Fig. 1: mocap frames, blend frames and the pose at impact.
4. On the walking sample, mid-stride: the impact simulated with the rigid-body ragdoll (Section V-C), a
   filmstrip like Fig. 9 (coloured as Fig. 6) with the return frame by frame, the contact with and
   without anticipation, and each bone's angular speed against the capture's (``tools/demo_impact.py``).

Usage: ``python tools/demo.py [--blend sample_blends/guard.blend] [--out out] [--quick]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

import anticipation_addon  # noqa: E402
from anticipation_addon.adapters import render  # noqa: E402
from anticipation_addon.adapters.analysis import analyse, format_report, rig_report  # noqa: E402

COM_COLOUR = (0.95, 0.1, 0.1, 1.0)
POLYGON_COLOUR = (0.1, 0.55, 0.95, 1.0)


def find_armature() -> bpy.types.Object:
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    if len(arms) != 1:
        raise SystemExit(f"demo: expected one armature in the sample, found {len(arms)}")
    return arms[0]


def render_balance(obj: bpy.types.Object, scene: bpy.types.Scene, out: Path, n: int, size: tuple[int, int]
                   ) -> list[Path]:
    """Render ``n`` frames with the ground-projected COM and the support polygon (Section IV, Fig. 5)."""
    a = analyse(obj, scene)
    sup, mpu = a.support, a.model.metres_per_unit
    frames = a.data.frames
    picks = np.linspace(0, len(frames) - 1, n + 2)[1:-1].round().astype(int)

    def overlays(frame: int) -> None:
        render.clear_overlays()
        i = int(np.argmin(np.abs(frames - frame)))
        poly = sup.polygon(i)
        z = sup.ground + 0.004 / mpu
        if len(poly) >= 3:
            render.make_polygon_object("support polygon", poly, z, POLYGON_COLOUR, scene=scene)
        com = sup.com[i]
        render.make_marker_object("COM", (com[0], com[1], z), 0.03 / mpu, COM_COLOUR, scene=scene)
        render.make_marker_object("COM height", tuple(com), 0.025 / mpu, COM_COLOUR, scene=scene)

    paths = render.render_frames(scene, [int(frames[i]) for i in picks], out, "balance", resolution=size,
                                 before_frame=overlays)
    render.clear_overlays()
    return paths


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--blend", default=str(ROOT / "sample_blends" / "guard.blend"))
    p.add_argument("--out", default=str(ROOT / "out"))
    p.add_argument("--quick", action="store_true", help="smaller renders")
    p.add_argument("--walk", default=str(ROOT / "sample_blends" / "walk.blend"),
                   help="the walking sample for stage 4 (the impact)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    size = (320, 400) if args.quick else (480, 600)
    bpy.ops.wm.open_mainfile(filepath=str(Path(args.blend).resolve()))
    anticipation_addon.register()
    scene = bpy.context.scene
    obj = find_armature()
    bpy.context.view_layer.objects.active = obj
    res = bpy.ops.anticipation.map_rig()
    if "FINISHED" not in res:
        raise SystemExit("demo: the sample's rig could not be mapped")

    print("== 1. Rig model (Sections III-B, IV)")
    report = rig_report(obj, scene)
    print(format_report(report))

    print("\n== 2. COM and support polygon renders (Fig. 5)")
    t0 = time.perf_counter()
    paths = render_balance(obj, scene, out, 4, size)
    strip = render.compose_strip(paths, out / "balance_strip.png")
    print(f"rendered {len(paths)} frames in {time.perf_counter() - t0:.1f} s: {strip}")

    from demo_bake import run_bake  # tools/demo_bake.py

    print("\n== 3. Anticipation bake (Sections III-V)")
    run_bake(obj, scene, out, size)

    from demo_impact import run_impact  # tools/demo_impact.py

    print("\n== 4. The impact: rigid-body ragdoll and return, mid-stride (Section V-C)")
    run_impact(out, Path(args.walk))
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    sys.exit(main(sys.argv[1:]))
