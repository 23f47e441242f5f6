"""Validate and build the Blender extension zips with no `blender` binary (`make build`, `make validate`).

An extension's root must hold ``blender_manifest.toml`` next to ``__init__.py``; the repository keeps the
manifest at its top and the package in ``anticipation_addon/``.  This script therefore stages
``build/extension/`` = the manifest + the contents of ``anticipation_addon/`` (no ``__pycache__``, no
``*.pyc``, no dot-files) + the wheels the manifest lists, then runs Blender's own ``blender_ext.py``
(shipped inside the installed ``bpy`` wheel, found without importing ``bpy``):

- ``validate`` on the staging folder, with the extension platform's tag list;
- ``build --split-platforms``: one zip per platform in ``build/``, each holding only its own wheel;
- ``validate`` on every zip built.

Usage: ``python tools/build_extension.py [--validate-only] [--output-dir DIR] [--stage-dir DIR] [--json]``.
``--validate-only`` needs no wheels.  The built zips are printed as ``built: PLATFORM PATH BYTES``
(or as one JSON object with ``--json``).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = ROOT / "blender_manifest.toml"
PACKAGE = ROOT / "anticipation_addon"
BUILD = ROOT / "build"

#: Tags accepted by the Blender Extensions Platform (docs.blender.org, "Extensions Tags"), per type.
VALID_TAGS: dict[str, list[str]] = {
    "add-on": [
        "3D View", "Add Curve", "Add Mesh", "Animation", "Bake", "Camera", "Compositing", "Development",
        "Game Engine", "Geometry Nodes", "Grease Pencil", "Import-Export", "Lighting", "Material",
        "Modeling", "Mesh", "Node", "Object", "Paint", "Pipeline", "Physics", "Render", "Rigging", "Scene",
        "Sculpt", "Sequencer", "System", "Text Editor", "Tracking", "User Interface", "UV",
    ],
    "theme": ["Dark", "Light", "Colorful", "Inspired By", "Print", "Accessibility", "High Contrast"],
}

#: What never goes into the extension, whatever the package folder holds.
IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*.pyo", ".*", "*.blend1", "tests", "*.zip")


class BuildError(Exception):
    """Printed as one line, exit code 1."""


def find_blender_ext() -> Path:
    """Blender's ``blender_ext.py`` in the installed ``bpy`` wheel (``bpy/<X.Y>/scripts/addons_core/...``).

    ``$BLENDER_EXT_PY`` overrides.  ``bpy`` is located with :func:`importlib.util.find_spec`, which does
    not import it; when several version folders exist the highest one is used.
    """
    if env := os.environ.get("BLENDER_EXT_PY"):
        path = Path(env)
        if not path.is_file():
            raise BuildError(f"BLENDER_EXT_PY={env} is not a file")
        return path
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError(f"the bpy module is not installed for {sys.executable} (run `make` to create .venv)")
    hits: list[tuple[tuple[int, ...], Path]] = []
    for loc in spec.submodule_search_locations:
        for path in Path(loc).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"):
            version = path.parts[-6]
            if re.fullmatch(r"\d+(\.\d+)*", version):
                hits.append((tuple(int(x) for x in version.split(".")), path))
    if not hits:
        raise BuildError(f"blender_ext.py not found inside bpy at {list(spec.submodule_search_locations)}")
    return max(hits)[1]


def read_manifest(manifest: Path = MANIFEST) -> dict:
    with manifest.open("rb") as fh:
        return tomllib.load(fh)


def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def stage(stage_dir: Path, *, with_wheels: bool, manifest: Path = MANIFEST, package: Path = PACKAGE) -> Path:
    """Assemble the extension root in ``stage_dir`` (emptied first): manifest + package (+ wheels)."""
    if not (package / "__init__.py").is_file():
        raise BuildError(f"{package} is not a Python package (no __init__.py)")
    if stage_dir.exists():
        shutil.rmtree(stage_dir)
    shutil.copytree(package, stage_dir, ignore=IGNORE)
    if (stage_dir / manifest.name).exists():
        raise BuildError(f"{package} must not hold its own {manifest.name}")
    shutil.copy2(manifest, stage_dir / "blender_manifest.toml")
    if with_wheels:
        missing = []
        for rel in read_manifest(manifest).get("wheels", []):
            src = (manifest.parent / rel).resolve()
            if not src.is_file():
                missing.append(rel)
                continue
            dst = stage_dir / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            _link_or_copy(src, dst)
        if missing:
            raise BuildError(f"wheels missing: {', '.join(missing)} (run `make wheels` or "
                             "`python tools/fetch_wheels.py`)")
    return stage_dir


def _run(cmd: list[str]) -> str:
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    out = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0 or "FATAL_ERROR" in out:
        raise BuildError(f"{' '.join(cmd[2:4])} failed (exit {proc.returncode}):\n{out}")
    return out


def validate(path: Path, blender_ext: Path, tags_file: Path) -> str:
    """``blender_ext.py validate PATH`` (a staging folder or a built zip); raises on any error."""
    return _run([sys.executable, str(blender_ext), "validate", str(path), f"--valid-tags={tags_file}"])


def build(stage_dir: Path, output_dir: Path, blender_ext: Path, tags_file: Path) -> dict[str, Path]:
    """``blender_ext.py build --split-platforms``; returns ``{platform: zip path}``."""
    data = read_manifest(stage_dir / "blender_manifest.toml")
    output_dir.mkdir(parents=True, exist_ok=True)
    for old in output_dir.glob(f"{data['id']}-*.zip"):  # stale zips of an earlier version
        old.unlink()
    _run([sys.executable, str(blender_ext), "build", "--source-dir", str(stage_dir),
          "--output-dir", str(output_dir), "--split-platforms", f"--valid-tags={tags_file}"])
    zips = {}
    for platform in data.get("platforms", []):
        path = output_dir / f"{data['id']}-{data['version']}-{platform.replace('-', '_')}.zip"
        if not path.is_file():
            raise BuildError(f"blender_ext build did not produce {path}")
        zips[platform] = path
    return zips


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--validate-only", action="store_true", help="stage and validate; build nothing")
    p.add_argument("--output-dir", type=Path, default=BUILD, help="where the zips go (default build/)")
    p.add_argument("--stage-dir", type=Path, default=None, help="staging folder (default build/extension/)")
    p.add_argument("--manifest", type=Path, default=MANIFEST, help="manifest to use (default: the repo's)")
    p.add_argument("--package", type=Path, default=PACKAGE, help="package (default anticipation_addon/)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    args = p.parse_args(argv)
    output_dir = args.output_dir.resolve()
    stage_dir = (args.stage_dir or output_dir / "extension").resolve()
    try:
        blender_ext = find_blender_ext()
        stage(stage_dir, with_wheels=not args.validate_only, manifest=args.manifest.resolve(),
              package=args.package.resolve())
        output_dir.mkdir(parents=True, exist_ok=True)
        tags_file = output_dir / "valid_tags.json"
        tags_file.write_text(json.dumps(VALID_TAGS, indent=1))
        messages = [validate(stage_dir, blender_ext, tags_file)]
        zips: dict[str, Path] = {}
        if not args.validate_only:
            zips = build(stage_dir, output_dir, blender_ext, tags_file)
            messages += [validate(z, blender_ext, tags_file) for z in zips.values()]
    except (BuildError, OSError, tomllib.TOMLDecodeError) as exc:
        print(f"build_extension: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({"blender_ext": str(blender_ext), "stage_dir": str(stage_dir),
                          "zips": {k: str(v) for k, v in zips.items()},
                          "sizes": {k: v.stat().st_size for k, v in zips.items()}}))
        return 0
    print(f"blender_ext: {blender_ext}")
    print(f"validated: {stage_dir}")
    for platform, path in zips.items():
        print(f"built: {platform} {path} {path.stat().st_size}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
