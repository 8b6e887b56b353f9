#!/usr/bin/env python3
"""Build ReebRig's Blender extension: split-platform zips with bundled wheels.

``python scripts/build_extension.py [--platform linux-x64 ...] [--output-dir build/dist]``

1. Downloads binary wheels (``pip download --only-binary=:all: --no-deps``, CPython 3.11, Blender
   5.0's Python) of every run-time dependency except numpy, which Blender ships, for each target
   platform (linux-x64, windows-x64, macos-arm64, macos-x64) into ``build/wheels/`` -- a cache:
   a wheel already there is not downloaded again.
2. Lays out the extension in ``build/stage/`` (``__init__.py``, ``blender_manifest.toml``,
   ``batch.py``, ``core/``, ``operators/``, ``panels/``, ``wheels/``) and writes the wheel list
   into the staged manifest's ``wheels`` field.
3. Runs Blender's own extension tool (``blender_ext.py build --split-platforms``, found inside
   the bpy package or Blender's install) on the stage, one zip per platform, e.g.
   ``reebrig-0.1.0-linux_x64.zip``.

Only the standard library is used, so any Python 3.11 runs it.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BUILD = ROOT / "build"
WHEEL_CACHE = BUILD / "wheels"
STAGE = BUILD / "stage"

# Run-time dependencies bundled as wheels (pinned from requirements.txt where listed there).
# numpy is never bundled: Blender ships its own and two copies break the interpreter.
# scikit-image needs imageio, tifffile, lazy_loader, packaging and pillow; trimesh and networkx
# need only numpy. Blender already ships requests/certifi/urllib3/idna/zstandard. matplotlib
# (the quality report) needs contourpy, cycler, fonttools, kiwisolver, pyparsing, python-dateutil
# (which needs tzdata), packaging and pillow.
PACKAGES = ["networkx", "scipy", "trimesh", "scikit-image", "fast-simplification",
            "pillow", "imageio", "tifffile", "lazy_loader", "packaging", "matplotlib",
            "contourpy", "cycler", "fonttools", "kiwisolver", "pyparsing", "python-dateutil",
            "tzdata"]
NEVER = {"numpy", "bpy", "pytest", "playwright"}

# pip platform tags per Blender platform (pip expands each to the older compatible tags).
PLATFORMS = {
    "linux-x64": ["manylinux_2_28_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "windows-x64": ["win_amd64"],
    # The oldest macOS targets that the pinned scientific wheels are built for.
    "macos-arm64": ["macosx_12_0_arm64"],
    "macos-x64": ["macosx_12_0_x86_64"],
}
SOURCES = ["__init__.py", "blender_manifest.toml", "batch.py", "core", "operators", "panels"]


def pinned(names: list[str]) -> list[str]:
    """``name==version`` for names pinned in requirements.txt, the bare name otherwise."""
    pins = {}
    req = ROOT / "requirements.txt"
    if req.exists():
        for line in req.read_text().splitlines():
            m = re.match(r"\s*([A-Za-z0-9_.\-]+)\s*==\s*([^\s#;]+)", line)
            if m:
                pins[m.group(1).lower().replace("_", "-")] = m.group(2)
    out = []
    for name in names:
        key = name.lower().replace("_", "-")
        if key in NEVER:
            continue
        out.append(f"{name}=={pins[key]}" if key in pins else name)
    return out


def wheel_platforms(filename: str) -> str:
    """The platform tag field of a wheel file name (``any`` for pure-Python wheels)."""
    return filename[:-4].split("-")[-1]


def cached_wheel(requirement: str, tags: list[str]) -> Path | None:
    """A wheel in the cache that satisfies ``requirement`` for one of ``tags`` (or is pure)."""
    name, _, version = requirement.partition("==")
    stem = re.sub(r"[-_.]+", "_", name).lower()
    for whl in sorted(WHEEL_CACHE.glob("*.whl")):
        parts = whl.name[:-4].split("-")
        if re.sub(r"[-_.]+", "_", parts[0]).lower() != stem:
            continue
        if version and parts[1] != version:
            continue
        plat = parts[-1]
        if plat == "any" or any(_tag_matches(plat, tag) for tag in tags):
            return whl
    return None


def _tag_matches(wheel_plat: str, tag: str) -> bool:
    """Whether a wheel's platform field installs where pip's ``tag`` does (macOS: same
    architecture and a deployment target no newer than the tag's; manylinux: x86_64)."""
    for plat in wheel_plat.split("."):
        if plat == tag:
            return True
        if tag.startswith("macosx") and plat.startswith("macosx"):
            _, major, minor, arch = tag.split("_", 3)
            _, w_major, w_minor, w_arch = plat.split("_", 3)
            if w_arch == arch and (int(w_major), int(w_minor)) <= (int(major), int(minor)):
                return True
        if tag.startswith("manylinux") and plat.startswith("manylinux") and plat.endswith("x86_64"):
            return True
    return False


def download(platforms: list[str], quiet: bool = False) -> list[Path]:
    """Download (or reuse from the cache) every bundled wheel for ``platforms``."""
    WHEEL_CACHE.mkdir(parents=True, exist_ok=True)
    wheels: list[Path] = []
    for platform in platforms:
        tags = PLATFORMS[platform]
        for req in pinned(PACKAGES):
            hit = cached_wheel(req, tags)
            if hit is None:
                cmd = [sys.executable, "-m", "pip", "download", "--disable-pip-version-check",
                       "--no-deps", "--only-binary=:all:", "--python-version", "3.11",
                       "--implementation", "cp", "--abi", "cp311", "--abi", "abi3",
                       "--abi", "none", "-d", str(WHEEL_CACHE)]
                for tag in tags:
                    cmd += ["--platform", tag]
                cmd.append(req)
                if not quiet:
                    print(f"downloading {req} for {platform}", flush=True)
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL if quiet else None)
                hit = cached_wheel(req, tags)
                if hit is None:
                    raise SystemExit(f"build_extension: no {platform} wheel of {req} was found")
            if hit not in wheels:
                wheels.append(hit)
    return wheels


def find_blender_ext() -> Path:
    """Blender's extension command-line tool, from the bpy package or a Blender install."""
    env = os.environ.get("BLENDER_EXT")
    if env:
        return Path(env)
    try:
        import importlib.util
        spec = importlib.util.find_spec("bpy")
    except (ImportError, ValueError):
        spec = None
    candidates = []
    if spec and spec.submodule_search_locations:
        base = Path(list(spec.submodule_search_locations)[0])
        candidates += sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    candidates += sorted((ROOT / ".venv").glob(
        "lib/python3*/site-packages/bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    candidates += sorted((ROOT / ".venv").glob(
        "Lib/site-packages/bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not candidates:
        raise SystemExit("build_extension: blender_ext.py not found (install bpy in .venv, "
                         "or set BLENDER_EXT to the path of Blender's blender_ext.py)")
    return candidates[-1]


def toml_list(items: list[str]) -> str:
    return "[\n" + "".join(f'  "{item}",\n' for item in items) + "]"


def stage(wheels: list[Path], platforms: list[str]) -> Path:
    """Copy the extension's files and wheels into ``build/stage`` with a filled-in manifest."""
    if STAGE.exists():
        shutil.rmtree(STAGE)
    STAGE.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in SOURCES:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, STAGE / name, ignore=ignore)
        elif src.exists():
            shutil.copy2(src, STAGE / name)
    (STAGE / "wheels").mkdir()
    for whl in wheels:
        shutil.copy2(whl, STAGE / "wheels" / whl.name)
    manifest = (ROOT / "blender_manifest.toml").read_text()
    manifest = re.sub(r"(?ms)^wheels\s*=\s*\[.*?\]\s*$", "", manifest)
    manifest = re.sub(r"(?ms)^platforms\s*=\s*\[.*?\]\s*$", "", manifest)
    lines = (f"platforms = {toml_list(platforms)}\n"
             f"wheels = {toml_list(['./wheels/' + w.name for w in wheels])}\n")
    # Top-level keys must come before the first [table].
    first_table = re.search(r"(?m)^\[", manifest)
    at = first_table.start() if first_table else len(manifest)
    manifest = manifest[:at] + lines + "\n" + manifest[at:]
    tomllib.loads(manifest)  # fail here, not in Blender, if the edit broke the TOML
    (STAGE / "blender_manifest.toml").write_text(manifest)
    return STAGE


def build(platforms: list[str], output_dir: Path, quiet: bool = False) -> list[Path]:
    """Download wheels, stage and build one zip per platform; returns the zip paths."""
    wheels = download(platforms, quiet=quiet)
    stage(wheels, platforms)
    output_dir.mkdir(parents=True, exist_ok=True)
    before = set(output_dir.glob("*.zip"))
    tool = find_blender_ext()
    subprocess.run([sys.executable, str(tool), "build", "--split-platforms",
                    "--source-dir", str(STAGE), "--output-dir", str(output_dir)],
                   check=True, stdout=subprocess.DEVNULL if quiet else None)
    manifest = tomllib.loads((STAGE / "blender_manifest.toml").read_text())
    zips = [output_dir / f"{manifest['id']}-{manifest['version']}-{p.replace('-', '_')}.zip"
            for p in platforms]
    missing = [z for z in zips if not z.exists()]
    if missing:
        made = sorted(set(output_dir.glob("*.zip")) - before)
        raise SystemExit(f"build_extension: expected {missing[0].name}, blender_ext made "
                         f"{[m.name for m in made]}")
    return zips


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--platform", action="append", choices=sorted(PLATFORMS),
                        help="platform to build (repeatable; default: all four)")
    parser.add_argument("--output-dir", type=Path, default=BUILD / "dist",
                        help="folder for the zips (default: build/dist)")
    parser.add_argument("--download-only", action="store_true",
                        help="only fill the wheel cache build/wheels/")
    parser.add_argument("--quiet", action="store_true", help="print only the zip paths")
    args = parser.parse_args(argv)
    platforms = args.platform or list(PLATFORMS)
    if args.download_only:
        for whl in download(platforms, quiet=args.quiet):
            print(whl)
        return 0
    for path in build(platforms, args.output_dir.resolve(), quiet=args.quiet):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
