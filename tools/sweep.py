"""Issue 11's sweep: bake threats across every clip and frame rate and measure each bake with ``check``.

For each of the seven clips in ``../shared/mocap`` (``ANTICIPATION_MOCAP`` overrides), a frontal head
threat every 0.5 s of the clip wherever the lead time (the TTC) fits before it, with its azimuth
(-60..60 deg), speed (23-30 m/s), size (0.2-0.9) and TTC (0.3-0.8 s) drawn from a fixed seed.  The
``i``-th case of a run is baked at ``FPS[i % 4]`` (120, 60, 30, 24): the clip is imported with the scene
at that rate and the BVH importer's ``use_fps_scale=True``, and the sweep checks that the action was
resampled to it (its length scales with the rate).  Every case is baked (kinematic) and measured with
:func:`anticipation_addon.adapters.check.check_result` in one process.

It prints the counts (cases, skipped for lead time, baked, refused by reason, each bound's violations
with its worst figure, the block rate of the first contact) and writes every case to a JSON file.

    python tools/sweep.py                       # all cases, writes sweep.json
    python tools/sweep.py --every 3 --json out.json   # every third case only (a faster sample)
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

MOCAP = Path(os.environ.get("ANTICIPATION_MOCAP", ROOT.parent / "shared" / "mocap"))
FPS: tuple[int, ...] = (120, 60, 30, 24)
SEED = 11
STEP_S = 0.5


def bvh_header(path: Path) -> tuple[int, float]:
    """(frame count, frame time s) from a BVH file's MOTION header."""
    text = path.read_text(errors="replace")
    n = re.search(r"Frames:\s*(\d+)", text)
    dt = re.search(r"Frame Time:\s*([0-9.eE+-]+)", text)
    if n is None or dt is None:
        raise SystemExit(f"{path}: no MOTION header")
    return int(n.group(1)), float(dt.group(1))


def cases(clips: list[Path]) -> list[dict]:
    """Every case of the sweep in order, with its parameters drawn from :data:`SEED`."""
    rng = np.random.default_rng(SEED)
    out = []
    for path in clips:
        n, dt = bvh_header(path)
        duration = (n - 1) * dt
        for t in np.arange(STEP_S, duration, STEP_S):
            out.append({"clip": path.stem, "time_s": float(t), "azimuth": float(rng.uniform(-60, 60)),
                        "speed": float(rng.uniform(23, 30)), "size": float(rng.uniform(0.2, 0.9)),
                        "ttc": float(rng.uniform(0.3, 0.8)), "clip_fps": 1.0 / dt, "clip_frames": n})
    for i, c in enumerate(out):
        c["index"] = i
    return out


def assign_rates(selected: list[dict]) -> list[dict]:
    """Give the selected cases, in order, the frame rates of :data:`FPS` in turn."""
    for i, c in enumerate(selected):
        c["fps"] = FPS[i % len(FPS)]
    return selected


def import_at(path: Path, fps: int):
    """A fresh scene at ``fps`` with the clip imported and resampled to it; returns the armature."""
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    scene.render.fps, scene.render.fps_base = fps, 1.0
    bpy.ops.import_anim.bvh(filepath=str(path), update_scene_fps=False, update_scene_duration=True,
                            use_fps_scale=True)
    return bpy.context.object


def _reason(msg: str) -> str:
    """A refusal's message without its numbers and names, to count refusals by reason."""
    msg = re.sub(r"'[^']*'", "'…'", msg)
    return re.sub(r"-?\d+(\.\d+)?", "N", msg)[:160]


def run(selected: list[dict], log=print) -> dict:
    import bpy

    import anticipation_addon
    from anticipation_addon.adapters import bake, check

    if not hasattr(bpy.types.Object, "anticipation_threat"):
        anticipation_addon.register()
    groups: dict[tuple[str, int], list[dict]] = {}
    for c in selected:
        groups.setdefault((c["clip"], c["fps"]), []).append(c)
    t0 = time.perf_counter()
    resample = []
    for (clip, fps), group in groups.items():
        arm = import_at(MOCAP / f"{clip}.bvh", fps)
        scene = bpy.context.scene
        source = arm.animation_data.action
        start, end = source.frame_range
        c0 = group[0]
        expect = (c0["clip_frames"] - 1) * fps / c0["clip_fps"]
        resample.append({"clip": clip, "fps": fps, "frames": float(end - start), "expected": expect,
                         "ok": abs((end - start) - expect) <= 1.0})
        try:
            capture = check.Capture(arm, source, "", scene)
        except check.CheckError as exc:
            for c in group:
                c.update(status="refused", reason=f"check: {exc}")
            continue
        analysis = None
        for c in group:
            frame = int(round(start + c["time_s"] * fps))
            if c["time_s"] < c["ttc"] + 1.0 / fps:
                c.update(status="skipped", reason="the lead time (TTC) does not fit before the impact")
                continue
            c["frame"] = frame
            try:
                obj = bake.create_threat(arm, scene, frame=frame, azimuth_deg=c["azimuth"], speed=c["speed"],
                                         size=c["size"], ttc=c["ttc"], name="sweep")
            except bake.BakeError as exc:
                c.update(status="refused", reason=str(exc))
                continue
            try:
                res = bake.bake_threat(obj, scene, analysis=analysis)
                analysis = res.poses.analysis
                rep = check.check_result(res.action, scene, capture)
                c.update(status="baked", failed=rep["failed"],
                         figures={k: {"value": f["value"], "bound": f["bound"], "pass": f["pass"],
                                      **({"frame": f["frame"]} if "frame" in f else {}),
                                      **({"bone": f["bone"]} if "bone" in f else {}),
                                      **({"capture": f["capture"]} if "capture" in f else {})}
                                  for k, f in rep["figures"].items()},
                         worst_bone=rep["figures"]["bone_speed"]["worst"][0])
            except (bake.BakeError, check.CheckError) as exc:
                c.update(status="refused", reason=str(exc))
            finally:
                try:
                    bake.clear_bake(arm, scene)
                except bake.BakeError:
                    pass
                bpy.data.objects.remove(obj)
        done = sum(1 for x in selected if "status" in x)
        log(f"{clip} @ {fps} fps: {len(group)} cases; {done}/{len(selected)} done, "
            f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return {"seconds": time.perf_counter() - t0, "resample": resample}


def summary(selected: list[dict], meta: dict) -> dict:
    baked = [c for c in selected if c.get("status") == "baked"]
    refused: dict[str, int] = {}
    for c in selected:
        if c.get("status") == "refused":
            refused[_reason(c["reason"])] = refused.get(_reason(c["reason"]), 0) + 1
    checks: dict[str, dict] = {}
    for c in baked:
        by_check: dict[str, list] = {}
        for name, f in c["figures"].items():
            if f["pass"] is None:
                continue
            cat = re.sub(r"_(l|r)$", "", name)
            cat = re.sub(r"^(seam)_\w+?_(position|angular)$", r"\1_\2", cat)
            cat = re.sub(r"^(balance)_(sustain|impact)_(\w+)$", r"\1_\3", cat)
            by_check.setdefault(cat, []).append(f)
        for cat, figs in by_check.items():
            s = checks.setdefault(cat, {"violations": 0, "of": 0, "worst": None})
            s["of"] += 1
            bad = [f for f in figs if f["pass"] is False]
            if bad:
                s["violations"] += 1
                f = max(bad, key=lambda f: _excess(f))
                if s["worst"] is None or _excess(f) > s["worst"]["excess"]:
                    s["worst"] = {"value": f["value"], "bound": f["bound"], "excess": _excess(f),
                                  "clip": c["clip"], "fps": c["fps"], "frame": c["frame"],
                                  **({"bone": f["bone"]} if "bone" in f else {})}
    clean = sum(1 for c in baked if not c["failed"])
    return {"cases": len(selected), "skipped_lead_time": sum(c.get("status") == "skipped" for c in selected),
            "baked": len(baked), "all_bounds_hold": clean, "refused": refused, "checks": checks,
            "resampled": all(r["ok"] for r in meta["resample"]), "seconds": meta["seconds"]}


def _excess(f: dict) -> float:
    v, b = f["value"], f["bound"]
    if isinstance(v, (int, float)) and isinstance(b, (int, float)):
        return float(v) - float(b) if v > b else float(b) - float(v)
    return 0.0


def print_summary(s: dict) -> None:
    print(f"sweep: {s['cases']} cases, {s['skipped_lead_time']} skipped (lead time does not fit), "
          f"{s['baked']} baked, {sum(s['refused'].values())} refused; {s['all_bounds_hold']} bakes hold "
          f"every bound; {s['seconds']:.0f} s; resampled to each rate: {s['resampled']}")
    for reason, n in sorted(s["refused"].items(), key=lambda kv: -kv[1]):
        print(f"  refused x{n}: {reason}")
    for cat, c in sorted(s["checks"].items()):
        w = c["worst"]
        worst = "" if w is None else (
            f"; worst {_num(w['value'])} vs bound {_num(w['bound'])} ({w['clip']} @ {w['fps']} fps, frame "
            f"{w['frame']}{', ' + w['bone'] if w.get('bone') else ''})")
        print(f"  {cat}: {c['violations']} of {c['of']} bakes violate{worst}")


def _num(v) -> str:
    return f"{v:.3g}" if isinstance(v, (int, float)) else str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default="sweep.json", help="write every case and the summary here")
    ap.add_argument("--every", type=int, default=1, help="run every N-th case only (a faster sample)")
    ap.add_argument("--clip", action="append", help="only these clips (file stems)")
    args = ap.parse_args(argv)
    clips = sorted(MOCAP.glob("*.bvh"))
    if args.clip:
        clips = [c for c in clips if c.stem in args.clip]
    if not clips:
        raise SystemExit(f"no clips in {MOCAP}")
    every = cases(clips)
    selected = assign_rates(every[::max(1, args.every)])
    meta = run(selected)
    s = summary(selected, meta)
    print_summary(s)
    Path(args.json).write_text(json.dumps({"summary": s, "resample": meta["resample"], "cases": selected},
                                          indent=1, default=float))
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)   # the bpy 4.2 module can crash in its own teardown once the add-on is registered
