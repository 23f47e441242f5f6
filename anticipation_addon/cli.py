"""Command line: ``python -m anticipation_addon CMD ...`` and ``blender -c anticipation CMD ...``.

Commands:
    rig IN.blend [--armature NAME] [--json OUT.json]
        Map the armature onto the paper's roles, print the role map, the scale, the per-frame COM
        support margin statistics and the planted feet.

Errors are one line on stderr and a non-zero exit code; nothing is written on error.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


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
    if not p.is_file():
        raise CliError(f"no such file: {path}")
    try:
        bpy.ops.wm.open_mainfile(filepath=str(p.resolve()))
    except RuntimeError as exc:
        raise CliError(f"cannot open {path}: {str(exc).strip().splitlines()[-1]}") from None


def find_armature(name: str | None):
    """The armature named ``name``, or the only armature in the file; CliError otherwise."""
    import bpy

    if name:
        obj = bpy.data.objects.get(name)
        if obj is None:
            raise CliError(f"no object named {name!r} in the file")
        if obj.type != "ARMATURE":
            raise CliError(f"{name!r} is a {obj.type.lower()} object, not an armature")
        return obj
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    if not arms:
        raise CliError("the file has no armature")
    if len(arms) > 1:
        names = ", ".join(sorted(o.name for o in arms))
        raise CliError(f"the file has {len(arms)} armatures ({names}): choose one with --armature NAME")
    return arms[0]


def cmd_rig(args: argparse.Namespace) -> int:
    """``rig``: map the rig and report COM margins and planted feet (Sections III-B and IV)."""
    import bpy

    from .adapters.analysis import analyze, format_report
    from .adapters.rig import RigError

    open_blend(args.blend)
    _ensure_registered()
    obj = find_armature(args.armature)
    try:
        report = analyze(obj, bpy.context.scene)
    except RigError as exc:
        raise CliError(str(exc)) from None
    for warning in report.get("warnings", []):
        print(f"anticipation: warning: {warning}", file=sys.stderr)
    print(format_report(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="anticipation",
                                description="Anticipation: characters that see a hit coming.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("rig", help="map an armature and report its COM, support polygon and planted feet")
    r.add_argument("blend", help="the .blend file to read")
    r.add_argument("--armature", help="armature object name (needed when the file has several)")
    r.add_argument("--json", help="also write the report as JSON to this path")
    r.set_defaults(func=cmd_rig)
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
        print(f"anticipation: error: {exc}", file=sys.stderr)
        return 2
