"""Download the wheels listed in ``blender_manifest.toml`` into ``wheels/`` (``make wheels``).

The manifest's ``wheels = [...]`` list is the single source of truth: each entry is a wheel file
name, from which the distribution, version, Python version, ABI and platform tags are read and passed
to ``pip download --only-binary=:all: --no-deps --platform ... --python-version ...`` (pip of the
running interpreter).  Files already present are skipped.  Afterwards every listed file must exist,
otherwise the script stops with a clear error (pip may have picked a different wheel).

Usage: ``python tools/fetch_wheels.py [--manifest PATH] [--dest DIR]``
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MANIFEST = ROOT / "blender_manifest.toml"
#: The Python of Blender 4.2 to 5.0, for pure-Python (``py3-none-any``) wheels.
BLENDER_PYTHON = "3.11"


class FetchError(Exception):
    """A wheel could not be fetched or the manifest is wrong: printed as one line, exit code 1."""


@dataclass(frozen=True)
class WheelSpec:
    """The parts of a wheel file name (PEP 427): ``{dist}-{version}(-{build})?-{py}-{abi}-{platform}.whl``."""

    path: str  # as written in the manifest, e.g. "./wheels/scipy-...whl"
    filename: str
    dist: str
    version: str
    python_tag: str
    abi_tag: str
    platform_tags: tuple[str, ...]

    @property
    def python_version(self) -> str:
        """``cp311`` -> ``3.11`` (what ``pip download --python-version`` takes); a pure ``py3`` wheel is
        fetched for Blender's Python, :data:`BLENDER_PYTHON`."""
        if self.python_tag.split(".")[0] == "py3":
            return BLENDER_PYTHON
        m = re.fullmatch(r"(?:cp|py)(\d)(\d+)", self.python_tag.split(".")[0])
        if m is None:
            raise FetchError(f"cannot read a Python version from tag {self.python_tag!r} of {self.filename}")
        return f"{m.group(1)}.{m.group(2)}"

    @property
    def implementation(self) -> str:
        return "cp" if self.python_tag.startswith("cp") else "py"

    def pip_args(self, dest: Path) -> list[str]:
        args = [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--no-deps",
                "--python-version", self.python_version, "--implementation", self.implementation,
                "--abi", self.abi_tag, "--dest", str(dest)]
        for plat in self.platform_tags:
            args += ["--platform", plat]
        args.append(f"{self.dist}=={self.version}")
        return args


def parse_wheel(path: str) -> WheelSpec:
    """Split a manifest wheel path into its PEP 427 parts."""
    filename = path.rsplit("/", 1)[-1]
    if not filename.endswith(".whl"):
        raise FetchError(f"manifest wheel {path!r} is not a .whl file")
    parts = filename[: -len(".whl")].split("-")
    if len(parts) not in (5, 6):
        raise FetchError(f"manifest wheel {path!r} does not follow the wheel file name convention")
    dist, version = parts[0], parts[1]
    python_tag, abi_tag, platform = parts[-3], parts[-2], parts[-1]
    return WheelSpec(path, filename, dist, version, python_tag, abi_tag, tuple(platform.split(".")))


def manifest_wheels(manifest: Path = MANIFEST) -> list[WheelSpec]:
    """The wheels the manifest lists, in order."""
    with manifest.open("rb") as fh:
        data = tomllib.load(fh)
    wheels = data.get("wheels")
    if not wheels:
        raise FetchError(f"{manifest} lists no wheels")
    return [parse_wheel(w) for w in wheels]


def fetch(manifest: Path = MANIFEST, dest: Path | None = None) -> list[Path]:
    """Download each listed wheel missing from ``dest`` (default: the manifest's folder); return all paths."""
    specs = manifest_wheels(manifest)
    base = manifest.parent
    paths: list[Path] = []
    for spec in specs:
        target = (dest / spec.filename) if dest is not None else (base / spec.path).resolve()
        paths.append(target)
        if target.is_file() and zipfile.is_zipfile(target):
            print(f"present: {target.relative_to(base) if target.is_relative_to(base) else target}")
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        print(f"fetching: {spec.filename}", flush=True)
        proc = subprocess.run(spec.pip_args(target.parent), check=False)
        if proc.returncode != 0:
            raise FetchError(f"pip download failed (exit {proc.returncode}) for {spec.filename}")
        if not target.is_file():
            got = sorted(p.name for p in target.parent.glob(f"{spec.dist}-{spec.version}-*.whl"))
            raise FetchError(f"pip did not produce {spec.filename} (found: {', '.join(got) or 'nothing'}); "
                             "fix the file name in blender_manifest.toml")
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise FetchError("missing after download: " + ", ".join(str(p) for p in missing))
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--manifest", type=Path, default=MANIFEST, help="blender_manifest.toml to read")
    p.add_argument("--dest", type=Path, default=None,
                   help="folder to download into (default: the manifest's own ./wheels/ paths)")
    args = p.parse_args(argv)
    try:
        paths = fetch(args.manifest.resolve(), args.dest.resolve() if args.dest else None)
    except (FetchError, OSError, tomllib.TOMLDecodeError) as exc:
        print(f"fetch_wheels: error: {exc}", file=sys.stderr)
        return 1
    total = sum(p.stat().st_size for p in paths)
    print(f"{len(paths)} wheels, {total / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
