"""Command line: ``python -m anticipation_addon CMD ...`` and ``blender -c anticipation CMD ...``.

Commands:
    rig IN.blend [--armature NAME] [--json OUT.json]
        Map the armature onto the paper's roles, print the role map, the scale, the per-frame COM
        support margin statistics and the planted feet.
    pose IN.blend [--threat NAME] [--json OUT.json]
        The threat's anticipation poses on its target armature: the sustained pose (rules and balance)
        and the startle pose per mapped bone, the control terms before and after balance, COM, COM_des,
        support margin and iterations (Sections III-B to IV).  Prints a short summary.
    figure4 IN.blend -o FIG.png [--armature NAME] [--threat NAME] [--frame N] [--cell WxH]
        Render the paper's Fig. 4 headless with Workbench: the origination pose, then rows of balanced
        sustained poses as the threat's position (right to left), speed (slow to fast) and size (small to
        large) change (Section III-C).  The threat is the file's threat Empty if it has one, else a
        volleyball at the head from in front on a frame with both feet planted.  Saves nothing.
    bake IN.blend -o OUT.blend [--armature NAME] [--threat NAME ...] [--new-threat KEY=VALUE,...] ...
        [--no-physics | [--tension T] [--transition return|search|auto] [--reaction-library NAME]
        [--impulse-threshold N_S] [--no-anticipation]] [--no-startle] [--report REPORT.json]
        Bake each threat's anticipation (Sections V-A and V-B) into a new action on its armature, with
        timeline markers and the threat's path, then simulate the impact (Section V-C, on by default;
        ``--no-physics`` skips it, ``--physics`` is accepted and changes nothing): the ragdoll's
        response keyed, the ball's deflected flight keyed, markers ``:contact`` and ``:release``; then
        blended back to the capture (``--transition return``, the default without a library) or into
        the best-matching frame of the reaction library ``--reaction-library NAME`` (the actions whose
        custom property ``anticipation_reaction`` is NAME; ``search`` always, ``auto``, the default with
        a library, when the contact impulse exceeds ``--impulse-threshold``, 30 N s), marker
        ``:reaction``.  ``--no-anticipation`` simulates the same threat on the unmodified capture.  Save
        OUT.blend (the input is not modified).

Errors are one line on stderr and a non-zero exit code (2 for a bad input or argument, 1 for an
internal error; ``ANTICIPATION_TRACEBACK=1`` shows its traceback); nothing is written on error: every
output path is checked before the work starts, an output may not be one of the inputs, and ``bake``'s
report is moved into place only after the .blend was saved.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NoReturn


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse whose argument errors are one line, like every other error (the usage is in ``--help``)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see --help)\n")


def _ensure_registered() -> None:
    """Register the add-on's properties when run as a plain package (``python -m``), not as an extension."""
    import bpy

    if not hasattr(bpy.types.Object, "anticipation_rig"):
        from . import register

        register()


def open_blend(path: str) -> None:
    """Open ``path`` as the current file, or a CliError if it cannot be."""
    import bpy

    p = Path(path)
    if p.is_dir():
        raise CliError(f"{path} is a folder: give the .blend file to read")
    if not p.is_file():
        raise CliError(f"no such file: {path} (check the name and the folder)")
    try:
        bpy.ops.wm.open_mainfile(filepath=str(p.resolve()))
    except RuntimeError as exc:
        reason = str(exc).strip().splitlines()[-1].removeprefix("Error: ").split(" in file ")[0]
        raise CliError(f"cannot open {path} as a Blender file ({reason}): choose a .blend saved by Blender"
                       ) from None


def _find_one(name: str | None, accept, what: str, not_it, none_hint: str, flag: str):
    """The object named ``name`` (``accept`` must take it, else ``not_it(obj)`` is the error), or the only
    object in the file that ``accept`` takes; CliError otherwise."""
    import bpy

    if name:
        obj = bpy.data.objects.get(name)
        if obj is None:
            raise CliError(f"no object named {name!r} in the file")
        if not accept(obj):
            raise CliError(not_it(obj))
        return obj
    found = [o for o in bpy.data.objects if accept(o)]
    if not found:
        raise CliError(f"the file has no {what}{none_hint}")
    if len(found) > 1:
        names = ", ".join(sorted(o.name for o in found))
        raise CliError(f"the file has {len(found)} {what}s ({names}): choose one with {flag} NAME")
    return found[0]


def find_armature(name: str | None):
    """The armature named ``name``, or the only armature in the file; CliError otherwise."""
    return _find_one(name, lambda o: o.type == "ARMATURE", "armature",
                     lambda o: f"{o.name!r} is not an armature (its type is {o.type.title()})", "",
                     "--armature")


def cmd_rig(args: argparse.Namespace) -> int:
    """``rig``: map the rig and report COM margins and planted feet (Sections III-B and IV)."""
    import bpy

    from .adapters.analysis import format_report, rig_report
    from .adapters.rig_read import RigError

    json_path = _open_for_report(args)
    obj = find_armature(args.armature)
    try:
        report = rig_report(obj, bpy.context.scene)
    except RigError as exc:
        raise CliError(str(exc)) from None
    return _emit(report, format_report(report), json_path, json.dumps(report, indent=1))


def _open_for_report(args: argparse.Namespace) -> Path | None:
    """Check ``--json`` can be written (before any work), open the input and register the add-on; the
    JSON path, if one was given."""
    json_path = check_writable(args.json, "JSON report", inputs=[args.blend]) if args.json else None
    open_blend(args.blend)
    _ensure_registered()
    return json_path


def _emit(report: dict, summary: str, json_path: Path | None, text: str) -> int:
    """Write the JSON report ``text`` (whole or not at all) before anything is printed, then the
    report's warnings on stderr and ``summary`` on stdout."""
    if json_path is not None:
        write_text(json_path, text, "JSON report")
    for warning in report.get("warnings", []):
        print(f"anticipation: warning: {warning}", file=sys.stderr)
    print(summary)
    return 0


def find_threat(name: str | None):
    """The threat Empty named ``name``, or the only threat in the file; CliError otherwise."""
    from .adapters.threat_object import is_threat

    return _find_one(name, is_threat, "threat",
                     lambda o: f"{o.name!r} is not a threat (an Empty made by Add Threat)",
                     ": add one with Add Threat", "--threat")


def _plain(value):
    """``value`` with numpy scalars and arrays as Python numbers and lists (for JSON)."""
    import numpy as np

    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def format_pose_report(rep: dict) -> str:
    """The short human-readable summary of a ``pose`` report."""
    lines = [f"threat {rep['threat']!r} on {rep['armature']!r} (action {rep['action']!r}), impact at frame "
             f"{rep['impact_frame']:g}" + ("" if rep.get("startle_frame") is None
                                           else f", startle on frame {rep['startle_frame']:g}")]
    conv = "converged" if rep.get("converged") else "did NOT converge"
    m0, m1 = rep["support_margin_before_m"] * 100, rep["support_margin_after_m"] * 100
    lines.append(f"balance: {rep['iterations']} iterations, {conv}; support margin {m0:+.1f} -> {m1:+.1f} cm")
    before, after = rep["controls_before"], rep["controls_after"]
    lines.append("controls (before -> after): " + ", ".join(
        f"{k} {before[k]:.2f}->{after.get(k, float('nan')):.2f}" for k in before))
    com, des = rep["com_after_m"], rep["com_des_m"]
    lines.append(f"COM ({com[0]:.3f}, {com[1]:.3f}, {com[2]:.3f}) m, "
                 f"COM_des ({des[0]:.3f}, {des[1]:.3f}, {des[2]:.3f}) m")
    lines.append(f"sustained pose: {len(rep['sustained'])} mapped bones"
                 + ("" if rep.get("startle") is None else f"; startle pose: {len(rep['startle'])} bones"))
    return "\n".join(lines)


def cmd_pose(args: argparse.Namespace) -> int:
    """``pose``: the sustained and startle poses of a threat, as JSON (Sections III-B to IV)."""
    import bpy

    from .adapters.poses import PoseError, pose_report
    from .adapters.preview import compute

    json_path = _open_for_report(args)
    obj = find_threat(args.threat)
    try:
        report = _plain(pose_report(compute(obj, bpy.context.scene)))
        text = json.dumps(report, indent=1, allow_nan=False)
    except PoseError as exc:
        raise CliError(str(exc)) from None
    except ValueError:  # allow_nan=False: a non-finite number in the report
        raise CliError(f"no pose could be computed for threat {obj.name!r} (a value came out infinite): "
                       "check its speed, size and distance") from None
    return _emit(report, format_pose_report(report), json_path, text)


def _cell_size(text: str) -> tuple[int, int]:
    """argparse type of ``--cell``: ``WIDTHxHEIGHT`` in pixels."""
    import re

    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if m is None:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT in pixels (e.g. 160x200), not {text!r}")
    w, h = int(m.group(1)), int(m.group(2))
    if not (32 <= w <= 2000 and 32 <= h <= 2000):
        raise argparse.ArgumentTypeError(f"each side of a cell must be 32-2000 pixels, not {w}x{h}")
    return w, h


def cmd_figure4(args: argparse.Namespace) -> int:
    """``figure4``: render the paper's Fig. 4 grid (Section III-C) to a PNG; the .blend is not saved."""
    import bpy

    from .adapters.figures import render_figure4
    from .adapters.threat_object import ThreatError, is_threat, target_armature

    out = check_writable(args.output, "picture", inputs=[args.blend], suffix=".png", make_folders=True)
    open_blend(args.blend)
    _ensure_registered()
    scene = bpy.context.scene
    threat = find_threat(args.threat) if args.threat else None
    if threat is None:
        threats = [o for o in scene.objects if is_threat(o)]
        if args.armature:
            threats = [t for t in threats if t.anticipation_threat.target is not None
                       and t.anticipation_threat.target.name == args.armature]
        if len(threats) > 1:
            names = ", ".join(sorted(t.name for t in threats))
            raise CliError(f"the file has {len(threats)} threats ({names}): choose one with --threat NAME")
        threat = threats[0] if threats else None
    if args.armature or threat is None:
        obj = find_armature(args.armature)
    else:
        try:
            obj = target_armature(threat, scene)
        except ThreatError as exc:
            raise CliError(str(exc)) from None
    if threat is not None and threat.anticipation_threat.target != obj:
        raise CliError(f"threat {threat.name!r} does not target armature {obj.name!r}")
    try:
        fig = render_figure4(obj, scene, out, cell=args.cell, frame=args.frame, threat_obj=threat)
    except ValueError as exc:  # FigureError, PoseError, RigError, ThreatError: a clear message
        raise CliError(str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)) from None
    for note in fig.notes:
        print(f"anticipation: warning: {note}", file=sys.stderr)
    n = sum(len(v) for v in fig.rows.values())
    print(f"wrote {fig.path} ({fig.size[0]}x{fig.size[1]} px): the origination pose at frame {fig.frame:g} "
          f"and {n} sustained poses of {fig.source}; solve {fig.solve_s:.1f} s, render {fig.render_s:.1f} s")
    return 0


#: The keys of ``bake --new-threat`` (azimuth/elevation in degrees, speed m/s, size 0..1, ttc s, frame).
NEW_THREAT_KEYS: tuple[str, ...] = ("target", "azimuth", "elevation", "speed", "size", "ttc", "frame")


def parse_new_threat(text: str) -> dict:
    """The values of one ``--new-threat target=head,azimuth=0,...,frame=120``; CliError naming the bad
    key or value.  ``frame`` (the impact frame) is required; the others default as in Add Threat."""
    import math

    from .core.threat import SPEED_HARD_RANGE, TARGET_REGIONS

    where = f"--new-threat {text!r}"
    spec: dict = {}
    parts = [p.strip() for p in text.split(",")]
    if not any(parts):
        raise CliError(f"{where}: give KEY=VALUE pairs, e.g. target=head,azimuth=0,frame=120")
    limits = {"azimuth": (-360.0, 360.0, "degrees"), "elevation": (-90.0, 90.0, "degrees"),
              "speed": (*SPEED_HARD_RANGE, "m/s"), "size": (0.0, 1.0, ""), "ttc": (0.0, 5.0, "s")}
    for part in parts:
        key, eq, value = part.partition("=")
        key, value = key.strip(), value.strip()
        if not eq:
            raise CliError(f"{where}: {part!r} is not KEY=VALUE")
        if key not in NEW_THREAT_KEYS:
            raise CliError(f"{where}: unknown key {key!r} (the keys are {', '.join(NEW_THREAT_KEYS)})")
        if key in spec:
            raise CliError(f"{where}: {key} is given twice")
        if key == "target":
            if value not in TARGET_REGIONS:
                raise CliError(f"{where}: target={value!r} is not one of {', '.join(TARGET_REGIONS)}")
            spec[key] = value
            continue
        try:
            num = float(value)
        except ValueError:
            raise CliError(f"{where}: {key}={value!r} is not a number") from None
        if not math.isfinite(num):
            raise CliError(f"{where}: {key}={value!r} is not a finite number")
        if key == "frame":
            if not num.is_integer():
                raise CliError(f"{where}: frame={value!r} must be a whole frame number")
            spec[key] = int(num)
            continue
        lo, hi, unit = limits[key]
        bad = not lo <= num <= hi or (key == "ttc" and num == 0.0)
        if bad:
            raise CliError(f"{where}: {key}={value} is outside {lo:g}..{hi:g}{' ' + unit if unit else ''}")
        spec[key] = num
    if "frame" not in spec:
        raise CliError(f"{where}: frame=N (the impact frame) is required")
    return spec


def check_writable(path: str, what: str, inputs: Sequence[str] = (), suffix: str | None = None,
                   make_folders: bool = False, others: Mapping[str, str] | None = None) -> Path:
    """``path`` if the ``what`` can be written there without touching the user's files: named with
    ``suffix`` (when given), not a folder, none of ``inputs``, none of ``others`` (path -> what it is,
    e.g. the other output), and its folder exists and can be written (or, with ``make_folders``, the
    nearest existing folder above it can); CliError otherwise."""
    try:
        return _check_writable(Path(path), what, inputs, suffix, make_folders, others or {})
    except OSError as exc:  # e.g. a file name longer than the system allows
        raise CliError(f"cannot write the {what} {path}: {exc.strerror or exc}") from None


def _check_writable(p: Path, what: str, inputs: Sequence[str], suffix: str | None, make_folders: bool,
                    others: Mapping[str, str]) -> Path:
    path = str(p)
    if suffix is not None and p.suffix.lower() != suffix:
        raise CliError(f"the {what} {path} must be named *{suffix} (e.g. {p.stem or 'out'}{suffix})")
    if p.is_dir():
        raise CliError(f"cannot write the {what} {path}: it is a folder; give a file name")
    taken = {**{src: "input file" for src in inputs}, **others}
    for src, role in taken.items():
        if p.resolve() == Path(src).resolve() or (p.exists() and Path(src).exists() and p.samefile(src)):
            keep = ("the input is kept as it is" if role == "input file"
                    else f"it does not replace the {role}")
            other = p.with_name(f"{p.stem}_baked{suffix}" if suffix else f"{p.stem}.json")
            raise CliError(f"the {what} {path} is also the {role}: choose another name (e.g. {other}) so "
                           f"that {keep}")
    folder = p.resolve().parent
    while make_folders and not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if folder.exists() and not folder.is_dir():
        raise CliError(f"cannot write the {what} {path}: {folder} is a file, not a folder")
    if not folder.is_dir():
        raise CliError(f"cannot write the {what} {path}: the folder {folder} does not exist; create it "
                       "first or choose another folder")
    if not os.access(folder, os.W_OK | os.X_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise CliError(f"cannot write the {what} {path}: permission denied; choose a folder you can "
                       "write to")
    return p


def _stage(path: Path, text: str, what: str) -> Path:
    """A hidden temporary file beside ``path`` holding ``text``: moved onto ``path`` with
    :func:`os.replace` once everything else was written, so that a failure leaves no half output."""
    try:
        fd, tmp = tempfile.mkstemp(dir=path.resolve().parent, prefix=f".{path.name}.", suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
    except OSError as exc:
        raise CliError(f"cannot write the {what} {path}: {exc.strerror or exc}") from None
    return Path(tmp)


def write_text(path: Path, text: str, what: str) -> None:
    """Write ``text`` to ``path`` whole or not at all; CliError if it cannot be written."""
    os.replace(_stage(path, text, what), path)


def format_bake_report(rep: dict) -> str:
    """One line per baked threat: its action, the phases' frames, balance and timings."""
    frames = ", ".join(f"{k} {v}" for k, v in rep["frames"].items() if v is not None)
    t = rep["timings_s"]
    return (f"threat {rep['name']!r}: baked into {rep['action']!r} on {rep['armature']!r} ({frames}); "
            f"balance {rep['balance']['iterations']} iterations; {t['total']:.2f} s (read {t['read']:.2f}, "
            f"balance {t['balance']:.2f}, synthesis {t['synthesis']:.2f}, keys {t['keys']:.2f})")


def _physics_options(args: argparse.Namespace):
    """The impact's settings (an :class:`.adapters.impact.ImpactSettings`), None with ``--no-physics``;
    CliError on options that contradict each other."""
    given = [flag for flag, on in (("--tension", args.tension is not None),
                                   ("--transition", args.transition is not None),
                                   ("--reaction-library", args.reaction_library is not None),
                                   ("--impulse-threshold", args.impulse_threshold is not None),
                                   ("--no-anticipation", args.no_anticipation)) if on]
    if args.physics and args.no_physics:
        raise CliError("--physics and --no-physics contradict each other: give one")
    if args.no_physics:
        if given:
            raise CliError(f"{', '.join(given)} needs the physics, which --no-physics turns off")
        return None
    tension = 0.5 if args.tension is None else args.tension
    if not (0.0 <= tension <= 1.0):
        raise CliError(f"--tension {tension:g} is outside 0..1 (0 relaxed, 1 tense)")
    library = args.reaction_library or ""
    if args.reaction_library is not None and not library.strip():
        raise CliError("--reaction-library needs a name (the actions' anticipation_reaction property)")
    transition = args.transition or ("auto" if library else "return")
    if transition == "search" and not library:
        raise CliError("--transition search needs --reaction-library NAME (the reaction actions' "
                       "anticipation_reaction property)")
    if transition == "return" and library:
        raise CliError(f"--reaction-library {library} is not used by --transition return: give "
                       "--transition search or auto")
    if args.impulse_threshold is not None and transition != "auto":
        raise CliError(f"--impulse-threshold is used only by --transition auto (not {transition})")
    from .adapters.impact import ImpactSettings
    from .adapters.reaction import DEFAULT_IMPULSE_THRESHOLD_N_S

    threshold = DEFAULT_IMPULSE_THRESHOLD_N_S if args.impulse_threshold is None else args.impulse_threshold
    if not threshold >= 0.0:
        raise CliError(f"--impulse-threshold {threshold:g} must be >= 0 N s")
    return ImpactSettings(tension=tension, transition=transition, anticipation=not args.no_anticipation,
                          reaction_library=library, impulse_threshold_n_s=threshold)


def format_impact_report(name: str, imp: dict) -> str:
    """One line of an impact's report: first part touched, contact, impulse, release, the ball after."""
    if imp["contact_frame"] is None:
        return f"physics: {name}: the ball touches nothing (no contact: the hold and the return stay)"
    impulse = sum(v * v for v in imp["impulse_n_s"]) ** 0.5
    d = ", ".join(f"{v:.2f}" for v in imp["ball_direction"])
    reaction = imp.get("reaction")
    after = (f"back on the capture at frame {imp['return_frame']}" if not reaction else
             f"into the reaction {reaction['action']!r} at its frame {reaction['frame']:g} (cost "
             f"{reaction['cost']:.3g}, blend {reaction['blend_frames']} frames)")
    return (f"physics: {name}: first touched {imp['first_touched']} at frame {imp['contact_frame']}, "
            f"impulse {impulse:.2f} N s, release frame {imp['release_frame']}, ball after "
            f"{imp['ball_speed_m_s']:.1f} m/s along ({d}), deflected {imp['deflection_deg']:.0f} deg, {after}"
            + ("" if imp["anticipation"] else " (from the capture, without the anticipation)"))


def cmd_bake(args: argparse.Namespace) -> int:
    """``bake``: bake threats' anticipation into new actions and save the result (Sections V-A, V-B),
    the impact simulated unless ``--no-physics`` (Section V-C)."""
    import bpy

    from .adapters.bake import BakeError, bake_all, create_threat
    physics = _physics_options(args)
    specs = [parse_new_threat(s) for s in args.new_threat or []]
    out = check_writable(args.output, "output file", inputs=[args.blend], suffix=".blend")
    report_path = None
    if args.report:
        report_path = check_writable(args.report, "report", inputs=[args.blend],
                                     others={args.output: "output file"})
    open_blend(args.blend)
    _ensure_registered()
    arm = find_armature(args.armature)
    scene = bpy.context.scene
    if physics is not None and physics.reaction_library:
        from .adapters.reaction import ReactionError, check_library

        try:
            check_library(arm, physics.reaction_library)
        except ReactionError as exc:
            raise CliError(str(exc)) from None
    names = list(dict.fromkeys(args.threat or []))
    for name in names:
        obj = bpy.data.objects.get(name)
        if obj is None:
            raise CliError(f"no threat named {name!r} in the file")
        if scene.objects.get(name) is None:
            raise CliError(f"threat {name!r} is not in the scene {scene.name!r}")
    startle = False if args.no_startle else None
    if not names and not specs:
        from .adapters.threat_object import scene_threats

        others = sorted(t.name for t in scene_threats(scene) if t.anticipation_threat.target != arm)
        if others:
            print(f"anticipation: warning: not baked, not aimed at {arm.name!r}: {', '.join(others)}",
                  file=sys.stderr)
    try:
        for text, spec in zip(args.new_threat or [], specs, strict=True):
            try:
                obj = create_threat(arm, scene, frame=spec["frame"], target=spec.get("target", "head"),
                                    azimuth_deg=spec.get("azimuth", 0.0),
                                    elevation_deg=spec.get("elevation", 0.0), speed=spec.get("speed"),
                                    size=spec.get("size"), ttc=spec.get("ttc"), startle=not args.no_startle)
            except BakeError as exc:
                raise CliError(f"--new-threat {text!r}: {exc}") from None
            names.append(obj.name)
        results = bake_all(scene, armature=arm, threats=names or None, startle=startle,
                           physics=physics or False)
    except BakeError as exc:
        raise CliError(str(exc)) from None
    reports = [r.report for r in results]
    for rep in reports:
        for warning in rep["warnings"]:
            print(f"anticipation: warning: {rep['name']}: {warning}", file=sys.stderr)
        print(format_bake_report(rep))
        if physics is not None:
            print(format_impact_report(rep["name"], rep["impact"]))
    if physics is None:
        print("physics: off (--no-physics: the bake is the anticipation only)")
    staged = None
    if report_path is not None:
        doc = {"input": args.blend, "output": args.output, "armature": arm.name,
               "physics": physics is not None, "threats": reports}
        staged = _stage(report_path, json.dumps(_plain(doc), indent=1), "report")
    try:
        bpy.ops.wm.save_as_mainfile(filepath=str(out.resolve()), check_existing=False)
    except RuntimeError as exc:
        if staged is not None:
            staged.unlink()
        reason = str(exc).strip().splitlines()[-1].removeprefix("Error: ")
        raise CliError(f"cannot write the output file {args.output}: {reason}") from None
    if staged is not None:
        os.replace(staged, report_path)
    print(f"wrote {args.output}" + (f" and {args.report}" if args.report else ""))
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    """``check``: measure a bake against its capture with the motion-quality bounds; exit 1 when one fails."""
    from .adapters.check import CheckError, check_file

    if args.json:
        check_writable(args.json, "report")
    open_blend(args.blend)
    _ensure_registered()
    try:
        rep, lines = check_file(args.threat)
    except CheckError as exc:
        raise CliError(str(exc)) from None
    print("\n".join(lines))
    if args.json:
        Path(args.json).write_text(json.dumps(_plain(rep), indent=1))
    return 0 if rep["pass"] else 1


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="anticipation",
                                description="Anticipation: characters that see a hit coming.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("rig", help="map an armature and report its COM, support polygon and planted feet")
    r.add_argument("blend", help="the .blend file to read")
    r.add_argument("--armature", help="armature object name (needed when the file has several)")
    r.add_argument("--json", help="also write the report as JSON to this path")
    r.set_defaults(func=cmd_rig)
    q = sub.add_parser("pose", help="a threat's sustained and startle poses, controls, COM and balance")
    q.add_argument("blend", help="the .blend file to read")
    q.add_argument("--threat", help="threat Empty name (needed when the file has several)")
    q.add_argument("--json", help="write the report as JSON to this path")
    q.set_defaults(func=cmd_pose)
    f4 = sub.add_parser("figure4",
                        help="render the paper's Fig. 4 grid (threat position, speed, size) to a PNG")
    f4.add_argument("blend", help="the .blend file to read (it is not saved)")
    f4.add_argument("-o", "--output", required=True, help="the PNG to write")
    f4.add_argument("--armature", help="armature object name (needed when the file has several)")
    f4.add_argument("--threat", help="threat Empty name: its impact frame and target (default: the file's "
                    "only threat; with none, a volleyball at the head from in front)")
    f4.add_argument("--frame", type=float, help="the impact frame (default: the threat's, else a frame with "
                    "both feet planted)")
    f4.add_argument("--cell", type=_cell_size, default=(240, 300), metavar="WxH",
                    help="size of one picture in pixels (default 240x300)")
    f4.set_defaults(func=cmd_figure4)
    b = sub.add_parser("bake", help="bake threats' anticipation into new actions and save the file")
    b.add_argument("blend", help="the .blend file to read")
    b.add_argument("-o", "--output", required=True, help="the .blend file to write (not written on error)")
    b.add_argument("--armature", help="armature object name (needed when the file has several)")
    b.add_argument("--threat", action="append", metavar="NAME",
                   help="bake this threat Empty (repeatable; default: every threat in the file)")
    b.add_argument("--new-threat", action="append", metavar="KEY=VALUE,...",
                   help="add and bake a threat: target=head|chest|pelvis|auto, azimuth (deg, 0 = from the "
                   "front, +90 = from the left), elevation (deg), speed (m/s), size (0..1), ttc (s), "
                   "frame (impact frame, required); saved as threat, threat.001, ...")
    b.add_argument("--no-physics", action="store_true",
                   help="kinematic bake only: the anticipation, no simulated impact")
    b.add_argument("--physics", action="store_true",
                   help="simulate the impact (the default; kept for scripts that give it)")
    b.add_argument("--tension", type=float, metavar="T",
                   help="the body's tension in the impact, 0 (relaxed) to 1 (tense); default 0.5")
    b.add_argument("--transition", choices=("return", "search", "auto"),
                   help="after the simulated response: blend back to the capture (return; the default "
                   "without a library), into the best frame of the reaction library (search), or into it "
                   "only when the contact impulse exceeds --impulse-threshold (auto; the default with "
                   "--reaction-library)")
    b.add_argument("--reaction-library", metavar="NAME",
                   help="the reaction library: the actions whose custom property anticipation_reaction "
                   "is NAME, on the same rig")
    b.add_argument("--impulse-threshold", type=float, metavar="N_S",
                   help="with --transition auto: the contact impulse (N s) above which the result goes "
                   "into the reaction library; default 30")
    b.add_argument("--no-anticipation", action="store_true",
                   help="the same threat and physics on the unmodified capture (the with/without "
                   "comparison)")
    b.add_argument("--no-startle", action="store_true", help="no startle before the sustained pose")
    b.add_argument("--report", metavar="REPORT.json", help="write the phases, balance and timings as JSON")
    b.set_defaults(func=cmd_bake)
    c = sub.add_parser("check", help="measure a baked result against its capture (bone speeds, seams, feet, "
                       "balance, first contact, return); exit 1 when a bound fails")
    c.add_argument("blend", help="the baked .blend file to read")
    c.add_argument("--threat", help="threat Empty name (needed when the file has several bakes)")
    c.add_argument("--json", help="also write every figure, its bound and pass flag as JSON to this path")
    c.set_defaults(func=cmd_check)
    return p


def main(argv: list[str]) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse already printed its one-line message
        return int(exc.code or 0)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"anticipation: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:   # scipy (bundled with the extension) missing from this Python
        missing = (exc.name or "?").split(".")[0]
        print(f"anticipation: error: the add-on needs {missing}, which this Python cannot find: install it "
              f"(pip install {missing}), or run the command from Blender with the extension installed",
              file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of stdout left (``| head``): stop quietly, as other tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except Exception as exc:  # a bug, not the user's input: still one line unless asked for more
        if os.environ.get("ANTICIPATION_TRACEBACK"):
            raise
        first = (str(exc).strip().splitlines() or [""])[0]
        print(f"anticipation: internal error: {type(exc).__name__}: {first} (run again with "
              "ANTICIPATION_TRACEBACK=1 set and report the traceback)", file=sys.stderr)
        return 1
