"""Benchmark of the ragdoll engine (Section V-C, issue 12) on a real clip: ``make bench``'s physics part.

Usage: ``.venv/bin/python tools/bench_ragdoll.py [--clip CLIP] [--frame F] [--repeat N]``.

A frontal volleyball at 26 m/s is aimed at the head of the clip's character (default ``cmu_02_01_walk``
at 120 fps, impact on frame 95), the anticipation is baked, and the impact is simulated from the result
with the whole body (19 bodies, 18 joints, the ball).  For each number of substeps per frame and solver
iterations it prints the largest joint gap (how far the solver lets a joint come apart), the simulation
time and the first body touched; then, at the fastest setting whose gap stays under 0.5 cm and whose
ball touches the body part it touches at the bake's default, the best of ``--repeat`` runs of:

- ``build``: the temporary scene, its rigid-body world, bodies, joints, ball and their keys;
- ``simulate``: stepping and reading every body's matrix each frame, and its real-time factor (simulated
  seconds per compute second, the pre-roll frames counted as compute but not as simulated time);
- ``stepping``: Blender's bare ``scene.frame_set`` of the same world on the same frames (the part of
  ``simulate`` that is Blender's own), and its real-time factor;
- ``readback``: the contact, release and every bone's world matrix from the bodies;
- ``cleanup`` and ``total`` (reading the motion and the ragdoll included);
- the same at the bake's own default (:data:`anticipation_addon.adapters.ragdoll.SUBSTEP_S`,
  :data:`~anticipation_addon.adapters.ragdoll.SOLVER_ITERATIONS`), with its joint gap and first body touched;
- ``physics bake``: the whole physics part of a bake (``bake_threat(..., physics=ImpactSettings())``
  less the kinematic bake: simulation, keys of the response and the blend back, the ball's keys).

Each figure is printed beside the issue's reference (the best-known open Blender ragdoll add-on on the
same clip, frame rate and ball, on this machine class: build 0.18-0.25 s, 6-12x real time, bake
0.27-0.38 s).

The window is fixed (``max_s``, the contact's release does not end it) so that every run steps the same
frames.  The clips are read from ``../shared/mocap`` (or ``$ANTICIPATION_MOCAP``); without them the
script says so and exits 0.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for p in (ROOT, ROOT / "tests"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

MOCAP_DIR = Path(os.environ.get("ANTICIPATION_MOCAP", ROOT.parent / "shared" / "mocap"))
GAP_LIMIT_M = 0.005


def report(run, setting: tuple[int, int], why: str, repeat: int) -> None:
    """Best of ``repeat`` runs at ``setting`` (substeps, iterations): every timing, real-time factors,
    the ratio to Blender's bare stepping, the joint gap and the first body touched."""
    import numpy as np

    from anticipation_addon.core import ragdoll as rd

    best: dict[str, float] = {}
    gaps = []
    for _ in range(repeat):
        res = run(*setting)
        gaps.append(float(rd.joint_gaps(res.ragdoll, res.body_world).max()))
        for k, v in res.timings_s.items():
            best[k] = min(best.get(k, float("inf")), v)
    sim_s = (len(res.frames) - 1) / res.fps
    print(f"whole body: {len(res.ragdoll)} bodies, {int((res.ragdoll.parents >= 0).sum())} joints and the "
          f"ball; {len(res.frames)} frames ({sim_s:.3f} s) at {res.fps:.6g} fps, {setting[0]} substeps, "
          f"{setting[1]} iterations ({why}); best of {repeat}")
    print(f"  joint gap {max(gaps) * 100:.3f} cm (largest over the runs; limit {GAP_LIMIT_M * 100:g} cm), "
          f"first touched {res.first_touched}, impulse {np.linalg.norm(res.impulse):.2f} N s")
    print(f"  build     {best['build']:.3f} s  (reference add-on: 0.18-0.25 s)")
    print(f"  simulate  {best['simulate']:.3f} s  ({sim_s / best['simulate']:.1f}x real time; reference "
          f"add-on: 6-12x)")
    print(f"  stepping  {best['stepping']:.3f} s  ({sim_s / best['stepping']:.1f}x real time: Blender's "
          f"bare frame_set of the same world; simulate / stepping = "
          f"{best['simulate'] / best['stepping']:.2f})")
    print(f"  readback  {best['readback']:.3f} s")
    print(f"  cleanup   {best['cleanup']:.3f} s")
    print(f"  prepare   {best['prepare']:.3f} s  (reading the motion, the ragdoll, the predicted contact)")
    print(f"  total     {best['total']:.3f} s")
    sys.stdout.flush()


def physics_bake(thr, scene, repeat: int) -> None:
    """Best of ``repeat`` of the physics part of a bake: with physics less without (the kinematic bake)."""
    import time

    from anticipation_addon.adapters.bake import bake_threat
    from anticipation_addon.adapters.impact import ImpactSettings

    def timed(physics) -> float:
        t = time.perf_counter()
        bake_threat(thr, scene, physics=physics)
        return time.perf_counter() - t

    kin = min(timed(False) for _ in range(repeat))
    phys = min(timed(ImpactSettings()) for _ in range(repeat))
    print(f"physics bake: {phys - kin:.3f} s over the kinematic bake ({phys:.3f} s with physics, {kin:.3f} s "
          f"without; best of {repeat}; reference add-on's bake: 0.27-0.38 s)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", default="cmu_02_01_walk")
    ap.add_argument("--frame", type=int, default=95)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--max-s", type=float, default=0.5, help="simulated seconds after the switch")
    ap.add_argument("--no-sweep", action="store_true", help="skip the sweep of substeps and iterations")
    args = ap.parse_args(argv)
    if not (MOCAP_DIR / f"{args.clip}.bvh").exists():
        print(f"no clip {args.clip!r} in {MOCAP_DIR}: nothing to benchmark")
        return 0

    import bpy
    from conftest import ensure_registered, import_clip

    from anticipation_addon.adapters import ragdoll as ar
    from anticipation_addon.adapters.bake import bake_threat, create_threat
    from anticipation_addon.adapters.rig_read import scene_fps
    from anticipation_addon.adapters.threat_object import threat_from_object
    from anticipation_addon.core import ragdoll as rd

    ensure_registered()
    arm = import_clip(args.clip)
    scene = bpy.context.scene
    thr = create_threat(arm, scene, frame=args.frame, speed=26.0, startle=False, name="ball")
    threat = threat_from_object(thr, scene)
    action = bake_threat(thr, scene).action
    ball = rd.Ball.of(threat)

    def run(substeps: int | None = None, iterations: int = ar.SOLVER_ITERATIONS) -> ar.RagdollResult:
        return ar.simulate(arm, scene, action, ball, args.frame, substeps=substeps, iterations=iterations,
                           max_s=args.max_s, until_release=False)

    print(f"{args.clip}: impact on frame {args.frame}, volleyball at 26 m/s, {bpy.app.version_string}")
    default = (ar.default_substeps(scene_fps(scene)), ar.SOLVER_ITERATIONS)
    struck = run(*default).first_touched
    chosen, fastest = None, float("inf")
    for sub, it in ([] if args.no_sweep else [(s, i) for s in (1, 2, 3, 5, 10) for i in (5, 10)]):
        res = min((run(sub, it) for _ in range(2)), key=lambda r: r.timings_s["simulate"])
        gap = rd.joint_gaps(res.ragdoll, res.body_world).max()
        t = res.timings_s["simulate"]
        print(f"  {sub:2d} substeps, {it:2d} iterations: joint gap {gap * 100:.3f} cm, "
              f"simulate {t:.3f} s, first touched {res.first_touched}, contact frame {res.contact_frame}")
        if gap < GAP_LIMIT_M and res.first_touched == struck and t < fastest:
            chosen, fastest = (sub, it), t
    why = f"the fastest with the gap under {GAP_LIMIT_M * 100:g} cm and the default's first body touched"
    report(run, chosen or default, why if chosen else "the bake's default", args.repeat)
    if chosen is not None and chosen != default:
        report(run, default, "the bake's default", args.repeat)
    physics_bake(thr, scene, args.repeat)
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)   # bpy 4.2 can crash in its own teardown once an add-on with callbacks was registered
