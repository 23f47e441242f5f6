"""Benchmarks of Anticipation against Blender's own code on real mocap (`make bench`).

Usage: ``.venv/bin/python tools/bench.py [--only NAME ...] [--clip CLIP] [--list]``.

Sections (each a function registered with :func:`section`; add more the same way):

- ``fk``: forward kinematics (Section III-B skeleton) of every bone on every frame of a clip:
  Blender's own per-frame evaluation (``scene.frame_set`` + reading every pose bone's matrix with
  ``foreach_get``) against :func:`anticipation_addon.core.fk.world_matrices` on the same frames.
- ``write``: a new action with one key per frame per channel of every bone:
  ``bpy_extras.anim_utils.bake_action`` against :func:`anticipation_addon.adapters.action_io.write_action`.

- ``ragdoll``: the rigid-body impact (Section V-C): ragdoll build, simulation real-time factor against
  Blender's bare stepping of the same world, readback and the whole physics bake, at the substeps that
  keep the joint gap under 0.5 cm (``tools/bench_ragdoll.py``, which also runs alone).

Each timing is the best of a few runs.  The clips are read from ``../shared/mocap`` (or
``$ANTICIPATION_MOCAP``); when that folder is absent the script says so and exits 0.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

MOCAP_DIR = Path(os.environ.get("ANTICIPATION_MOCAP", ROOT.parent / "shared" / "mocap"))
DEFAULT_CLIP = "cmu_02_01_walk"

#: name -> (function(clip path) -> None, one-line description), in registration order.
SECTIONS: dict[str, tuple[Callable[[Path], None], str]] = {}


def section(name: str, description: str):
    """Register a benchmark section under ``name``."""

    def register(func: Callable[[Path], None]) -> Callable[[Path], None]:
        SECTIONS[name] = (func, description)
        return func

    return register


def best_of(func: Callable[[], object], repeat: int) -> tuple[float, object]:
    """(best wall time in seconds, last result) of ``repeat`` calls of ``func``."""
    best, result = float("inf"), None
    for _ in range(repeat):
        start = time.perf_counter()
        result = func()
        best = min(best, time.perf_counter() - start)
    return best, result


def compare(theirs: Callable[[], object], ours: Callable[[], object], rounds: int, ours_repeat: int
            ) -> tuple[float, float]:
    """Best times of ``theirs`` and ``ours``, measured in alternation so that a busy machine slows both
    alike; ``ours`` runs ``ours_repeat`` times per round."""
    best_theirs = best_ours = float("inf")
    for _ in range(rounds):
        best_theirs = min(best_theirs, best_of(theirs, 1)[0])
        best_ours = min(best_ours, best_of(ours, ours_repeat)[0])
    return best_theirs, best_ours


def load_clip(path: Path):
    """A fresh scene with the clip imported by Blender's BVH importer; returns the armature object."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.import_anim.bvh(filepath=str(path), update_scene_fps=True, update_scene_duration=True)
    obj = bpy.context.object
    if obj is None or obj.type != "ARMATURE":
        raise RuntimeError(f"importing {path} gave no armature")
    return obj


def ratio_line(label: str, theirs_name: str, theirs: float, ours: float, what: str) -> str:
    return (f"{label}: {theirs_name} {theirs:.4g} s, ours {ours:.4g} s, ratio {theirs / ours:.0f}x "
            f"({what})")


@section("fk", "forward kinematics of every bone on every frame vs frame_set + pose bone matrices")
def bench_fk(path: Path) -> None:
    import bpy
    import numpy as np

    from anticipation_addon.adapters.action_io import read_pose_channels
    from anticipation_addon.adapters.armature import skeleton_from_armature
    from anticipation_addon.core.fk import world_matrices

    obj = load_clip(path)
    skel = skeleton_from_armature(obj)
    pose, _ = read_pose_channels(obj)
    frames = [int(f) for f in pose.frames]
    scene = bpy.context.scene
    bones = obj.pose.bones
    buf = np.empty(len(bones) * 16, dtype=np.float32)

    def blender() -> None:
        for f in frames:
            scene.frame_set(f)
            bones.foreach_get("matrix", buf)

    mats = world_matrices(skel, pose)
    assert mats.shape == (len(frames), len(skel), 4, 4)
    theirs, ours = compare(blender, lambda: world_matrices(skel, pose), 5, 10)
    what = f"{len(frames)} frames, {len(skel)} bones"
    print(ratio_line("FK", "blender", theirs, ours, what))
    theirs_again, both = compare(blender, lambda: world_matrices(skel, read_pose_channels(obj)[0]), 3, 3)
    print(ratio_line("FK including reading the action", "blender", theirs_again, both, what))


@section("write", "a new action of every bone on every frame vs bpy_extras.anim_utils.bake_action")
def bench_write(path: Path) -> None:
    import bpy
    from bpy_extras.anim_utils import bake_action

    from anticipation_addon import compat
    from anticipation_addon.adapters.action_io import action_fcurves, read_pose_channels, write_action

    obj = load_clip(path)
    original = obj.animation_data.action
    pose, _ = read_pose_channels(obj)
    frames = [int(f) for f in pose.frames]
    options = compat.bake_options(do_pose=True, do_visual_keying=True, do_location=True, do_rotation=True,
                                  do_scale=True)

    made: list = []

    def blender() -> None:
        compat.assign_action(obj, original)
        made.append(bake_action(obj, action=None, frames=frames, bake_options=options))

    def ours() -> None:
        made.append(write_action(obj, "bench", pose))

    def ours_with_reading() -> None:
        compat.assign_action(obj, original)
        made.append(write_action(obj, "bench", read_pose_channels(obj)[0]))

    blender()
    baked_curves = len(action_fcurves(made[-1], obj))
    ours()
    our_curves = len(action_fcurves(made[-1], obj))
    theirs_t, ours_t = compare(blender, ours, 3, 3)
    theirs_again, both_t = compare(blender, ours_with_reading, 2, 2)
    theirs_t = min(theirs_t, theirs_again)
    compat.assign_action(obj, original)
    for action in made:
        bpy.data.actions.remove(action)
    what = (f"{len(frames)} frames, {len(pose.rotation[0])} bones, {our_curves} F-Curves ours, "
            f"{baked_curves} baked")
    print(ratio_line("write", "bake_action", theirs_t, ours_t, what))
    print(ratio_line("write including reading the action", "bake_action", theirs_t, both_t, what))


@section("pose", "sustained pose: rules + BFGS balance per threat (median ms, iterations), Section IV")
def bench_pose(path: Path) -> None:
    """Median time of the rules + balance for threats from many directions on a standing frame.

    The aim for live preview is a median <= 5 ms.  Measured on the standing stretch of
    cmu_131_01 (3dsMax CMU), for 5 azimuths x 3 elevations x 2 sizes at the head, one after the other on
    the same frame, as live preview re-solves it while the threat is dragged: the first solve also builds
    the frame's point rig (printed apart), the others reuse it.
    """
    import bpy
    import numpy as np

    from anticipation_addon.adapters.analysis import analyse
    from anticipation_addon.core import anticipation as A
    from anticipation_addon.core.threat import Threat, aim_direction, mass_from_size, radius_from_size

    clip = MOCAP_DIR / "cmu_131_01_start_walk_stop_3dsmax.bvh"
    obj = load_clip(clip if clip.exists() else path)
    a = analyse(obj, bpy.context.scene)
    both = a.support.planted["l"] & a.support.planted["r"]
    fi = int(np.flatnonzero(both)[len(np.flatnonzero(both)) // 2])
    world, model = a.world, a.model
    la = min(fi + A.lookahead_frames(a.fps), len(world) - 1)
    ch = A.frame_channels(a.data.pose, fi)
    com_la = model.com(world[la][None])[0]
    facing, left = model.frame(world[fi:fi + 1])
    head = model.points(world[fi:fi + 1])["head"][0]
    times, cpu, iters, evals = [], [], [], []
    for az in (-60, -30, 0, 30, 60):
        for el in (-10, 5, 20):
            for size in (0.2, 0.8):
                frm = aim_direction(az, el, facing[0], left[0])
                thr = Threat(collision_point=head, direction=-frm, speed=26.0, radius=radius_from_size(size),
                             mass=mass_from_size(size), size=size, metres_per_unit=model.metres_per_unit)
                t0, c0 = time.perf_counter(), time.thread_time()
                res = A.sustained_pose(model, world[fi], ch, thr, com_la, a.support.ground)
                times.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
                iters.append(res.balance.iterations)
                evals.append(res.balance.evaluations)
    first = times[0] * 1e3
    med = float(np.median(times)) * 1e3
    lo, hi = min(times) * 1e3, max(times) * 1e3
    print(f"pose: rules + balance median {med:.1f} ms (min {lo:.1f}, max {hi:.1f}; first solve on the frame "
          f"{first:.1f} ms) over {len(times)} threats on frame {a.data.frames[fi]:g} of {obj.name}; "
          f"aim 5 ms / median = {5.0 / med:.2f}; CPU time median {np.median(cpu) * 1e3:.1f} ms (the wall "
          f"time also counts waiting for a core); iterations median {np.median(iters):g} "
          f"(min {min(iters)}, max {max(iters)}), pose-model evaluations median {np.median(evals):g}")


@section("live", "live pose preview: a threat dragged around the character, one update per move, Section III")
def bench_live(path: Path) -> None:
    """Median time of one live-preview update (solve + writing the preview action) while a threat moves.

    The threat is dragged in 2-degree steps from 40 degrees on the character's right to 40 on its left,
    re-aimed by its azimuth each step as the panel's control does, and the depsgraph handler's work
    (:func:`anticipation_addon.adapters.preview.live_update`) runs after each move.
    """
    import math

    import bpy
    import numpy as np

    import anticipation_addon
    from anticipation_addon.adapters.bake import create_threat
    from anticipation_addon.adapters.preview import end_preview, live_update, preview_pose
    from anticipation_addon.adapters.threat_object import aim_object

    clip = MOCAP_DIR / "cmu_131_01_start_walk_stop_3dsmax.bvh"
    obj = load_clip(clip if clip.exists() else path)
    if not hasattr(bpy.types.Object, "anticipation_threat"):
        anticipation_addon.register()
    scene = bpy.context.scene
    threat = create_threat(obj, scene, frame=95, azimuth_deg=-40.0, name="drag")
    preview_pose(threat, scene)
    solve, write = [], []
    for az in np.arange(-40.0, 40.1, 2.0):
        threat.anticipation_threat.azimuth = math.radians(float(az))
        aim_object(threat, scene)
        for res in live_update(scene):
            if res.error:
                raise RuntimeError(res.error)
            solve.append(res.seconds_solve)
            write.append(res.seconds_write)
    end_preview(obj)
    total = np.array(solve) + np.array(write)
    med = float(np.median(total)) * 1e3
    print(f"live: preview update median {med:.1f} ms (solve {np.median(solve) * 1e3:.1f} ms, write "
          f"{np.median(write) * 1e3:.1f} ms) over {len(total)} moves of a dragged threat: "
          f"{1e3 / med:.0f} updates per second")


@section("bake", "kinematic bake of one threat on a 120 Hz clip: real-time factor and its split, Section V")
def bench_bake(path: Path) -> None:
    """Clip seconds of the baked window (recognition to return) per second of compute (aim >= 20x).

    Two figures, each the best of 5 (a shared machine's timings drift) with the split of
    ``report["timings_s"]`` (start to end of ``bake_threat``): **cold**, the first bake of a freshly
    loaded clip (the source is read and measured: the rig model, the feet on every frame for the
    support, the world matrices where the bake reads them), the headline; **warm**, a re-bake after
    moving the threat, which is what an animator does next (the source's keys are read again and found
    unchanged, so its analysis is reused: ``report["read_reused"]``).
    """
    import math

    import bpy
    import numpy as np

    import anticipation_addon
    from anticipation_addon.adapters.analysis import clear_cache
    from anticipation_addon.adapters.bake import bake_threat, create_threat
    from anticipation_addon.adapters.threat_object import aim_object

    clip = MOCAP_DIR / "cmu_131_01_start_walk_stop_3dsmax.bvh"
    clip = clip if clip.exists() else path
    cold, warm = [], []
    for azimuths in ((20.0, 35.0), (20.0, 5.0), (20.0, 50.0), (20.0, 65.0), (20.0, -10.0)):
        obj = load_clip(clip)
        if not hasattr(bpy.types.Object, "anticipation_threat"):
            anticipation_addon.register()
        scene = bpy.context.scene
        threat = create_threat(obj, scene, frame=95, azimuth_deg=azimuths[0], startle=True, name="bench")
        clear_cache()   # cold: the bake reads and measures the clip itself, as after loading the file
        cold.append(bake_threat(threat, scene).report)
        pg = threat.anticipation_threat
        pg.keep_aimed = False
        pg.azimuth = math.radians(azimuths[1])   # the animator moves the threat and bakes again
        aim_object(threat, scene)
        warm.append(bake_threat(threat, scene).report)
    if any(r["read_reused"] for r in cold) or not all(r["read_reused"] for r in warm):
        raise RuntimeError("bench: the cold bakes must read the clip afresh and the warm ones reuse it")

    def line(label: str, runs: list[dict]) -> str:
        best = min(runs, key=lambda r: r["timings_s"]["total"])
        t = best["timings_s"]
        window_s = (best["window"][1] - best["window"][0] + 1) / best["fps"]
        parts = ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in t.items() if k != "total")
        median = np.median([r["timings_s"]["total"] for r in runs]) * 1e3
        return (f"{label}: window {window_s:.2f} s of clip at {best['fps']:.0f} fps in "
                f"{t['total'] * 1e3:.0f} ms "
                f"({parts}): real-time factor {window_s / t['total']:.1f}x, "
                f"{window_s / (t['total'] - t['read']):.1f}x without the read; aim 20x "
                f"(best of {len(runs)}; median total {median:.0f} ms)")

    print(line("bake, cold (first bake of a freshly loaded clip)", cold))
    print(line("bake, warm (re-bake after moving the threat; the unchanged clip's analysis reused)", warm))


@section("ragdoll", "rigid-body impact: build, real-time factor vs bare stepping, readback, bake (Sec. V-C)")
def bench_ragdoll(path: Path) -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_ragdoll as br

    br.main(["--clip", path.stem, "--repeat", "3"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", action="append", choices=sorted(SECTIONS), metavar="NAME",
                        help=f"run only this section (repeatable): {', '.join(SECTIONS)}")
    parser.add_argument("--clip", default=DEFAULT_CLIP,
                        help=f"clip name in the mocap folder (default {DEFAULT_CLIP})")
    parser.add_argument("--list", action="store_true", help="list the sections and exit")
    args = parser.parse_args(argv)
    if args.list:
        for name, (_func, description) in SECTIONS.items():
            print(f"{name}: {description}")
        return 0
    path = MOCAP_DIR / f"{args.clip}.bvh"
    if not path.exists():
        print(f"bench: no mocap clip at {path} (the shared/mocap folder beside the project); nothing to run")
        return 0
    import bpy

    print(f"bench: Blender {bpy.app.version_string}, clip {args.clip}")
    for name in args.only or list(SECTIONS):
        SECTIONS[name][0](path)
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)   # the bpy 4.2 module can crash in its own teardown once the add-on is registered
