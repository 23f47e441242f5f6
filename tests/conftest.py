"""Shared fixtures: real mocap from ../shared/mocap, imported with Blender's own BVH importer."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

#: Where the real clips live: beside the project, never inside it.  ANTICIPATION_MOCAP overrides.
MOCAP_DIR = Path(os.environ.get("ANTICIPATION_MOCAP", ROOT.parent / "shared" / "mocap"))

#: The seven clips, with their naming convention, frame rate and known metres per file unit.
CLIPS: dict[str, dict] = {
    "cmu_02_01_walk": {"convention": "mb_cmu", "fps": 120, "m_per_unit": 0.056444, "walk": True},
    "cmu_131_01_start_walk_stop_3dsmax": {"convention": "max_cmu", "fps": 120, "m_per_unit": 0.056444,
                                          "walk": True},
    "cmu_02_05_punch_strike_ccbase_60fps": {"convention": "cc_base", "fps": 60, "m_per_unit": 0.01},
    "eyesjapan_fighting-31-syotei-yokoyama": {"convention": "eyes", "fps": 30, "m_per_unit": 0.01},
    "eyesjapan_karate-07-kakato_otoshi-yokoyama": {"convention": "eyes", "fps": 30, "m_per_unit": 0.01},
    "eyesjapan_fighting-01-provocation-takiguchi": {"convention": "eyes_max", "fps": 30,
                                                    "m_per_unit": 0.0254},
    "eyesjapan_walk-03-sneak-yokoyama": {"convention": "eyes", "fps": 30, "m_per_unit": 0.01, "walk": True},
}


def clip_path(name: str) -> Path:
    """Path of a real clip; skips the test with a clear reason when ../shared/mocap is absent."""
    path = MOCAP_DIR / f"{name}.bvh"
    if not path.exists():
        pytest.skip(f"real mocap not found at {path} (the shared/mocap folder beside the project)")
    return path


def reset_blender() -> None:
    """A factory-fresh empty scene, without handlers that other tests' add-ons (Rigify) left behind.

    Rigify, enabled by the tests that build its meta-rig, keeps persistent load handlers that fail (and
    print to stderr) once a factory reset has removed its properties; a user's fresh Blender has none.
    """
    import bpy

    bpy.ops.wm.read_factory_settings(use_empty=True)
    for name in dir(bpy.app.handlers):
        handlers = getattr(bpy.app.handlers, name)
        if isinstance(handlers, list):
            for fn in [h for h in handlers if getattr(h, "__module__", "").startswith("rigify")]:
                handlers.remove(fn)


def import_clip(name: str):
    """A fresh empty scene with clip ``name`` imported by Blender's BVH importer; returns the armature."""
    import bpy

    path = clip_path(name)
    reset_blender()
    bpy.ops.import_anim.bvh(filepath=str(path), update_scene_fps=True, update_scene_duration=True)
    obj = bpy.context.object
    assert obj is not None and obj.type == "ARMATURE"
    return obj


def sweep_tool():
    """(``tools/sweep.py`` as a module, the seven real clips' paths sorted); skips the test where the
    clips are not all in :data:`MOCAP_DIR`."""
    sys.path.insert(0, str(ROOT / "tools"))
    import sweep

    clips = sorted(MOCAP_DIR.glob("*.bvh"))
    if {p.stem for p in clips} < set(CLIPS):
        pytest.skip(f"the seven real clips are not all in {MOCAP_DIR}")
    return sweep, clips


def ensure_registered() -> bool:
    """Register the add-on as Blender would (its CLASSES, properties, handlers and hooks) unless it is;
    True if this call registered it."""
    import bpy

    import anticipation_addon

    if hasattr(bpy.types.Object, "anticipation_threat"):
        return False
    anticipation_addon.register()
    return True


def chain_armature(name: str, bones: list[str], start: tuple = (0.0, 0.0, 1.0),
                   step: tuple = (0.0, 0.3, 0.0)):
    """A new armature object ``name`` in the scene (and active) whose ``bones`` form one chain, each
    ``step`` long from ``start``: no humanoid in it."""
    import bpy

    arm = bpy.data.armatures.new(name)
    obj = bpy.data.objects.new(name, arm)
    bpy.context.scene.collection.objects.link(obj)
    bpy.context.view_layer.objects.active = obj
    bpy.ops.object.mode_set(mode="EDIT")
    parent = None
    for i, bone in enumerate(bones):
        b = arm.edit_bones.new(bone)
        b.head = tuple(a + i * d for a, d in zip(start, step, strict=True))
        b.tail = tuple(a + (i + 1) * d for a, d in zip(start, step, strict=True))
        b.parent = parent
        parent = b
    bpy.ops.object.mode_set(mode="OBJECT")
    return obj


def other_rig_action(name: str | None = None):
    """An action (renamed ``name``) keyed on a new one-chain armature, whose bones map to no role of a
    humanoid rig; the active object is left as it was."""
    import bpy

    keep = bpy.context.view_layer.objects.active
    other = chain_armature("Other", ["a", "b", "c"])
    for f in (1, 20):
        for pb in other.pose.bones:
            pb.keyframe_insert("rotation_quaternion", frame=f)
    bpy.context.view_layer.objects.active = keep
    act = other.animation_data.action
    if name is not None:
        act.name = name
    return act


@pytest.fixture(scope="module")
def addon():
    """The add-on registered, and unregistered afterwards if this module registered it."""
    import anticipation_addon

    registered_here = ensure_registered()
    yield anticipation_addon
    if registered_here:
        anticipation_addon.unregister()


def action_keys(action, obj) -> dict:
    """(data path, index) -> every key's (frame, value) of ``action``'s F-Curves for ``obj``, float32 as
    Blender stores them (to compare an action byte for byte before and after)."""
    import numpy as np

    from anticipation_addon import compat

    out = {}
    for fc in compat.fcurves_of(action, obj):
        co = np.empty(2 * len(fc.keyframe_points), dtype=np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[(fc.data_path, fc.array_index)] = co
    return out


@pytest.fixture
def clean_scene():
    """An empty factory scene."""
    reset_blender()
    import bpy

    return bpy.context.scene


@pytest.fixture(params=sorted(CLIPS))
def clip_name(request) -> str:
    """Each of the seven real clips in turn."""
    return request.param


def pytest_sessionfinish(session, exitstatus):
    """Work around Blender 4.2's bpy module crashing at interpreter exit.

    The bpy 4.2 module segfaults in its own teardown once Rigify was imported, or once any property
    with a Python callback (an update or poll function, as the add-on's threat properties have) was
    registered, even after unregistering it; 5.0 does not.  The crash comes after every test has run
    and been reported, but would turn a green run into exit code 139: leave with pytest's own status.
    """
    import atexit

    bpy = sys.modules.get("bpy")
    if "rigify" in sys.modules or (bpy is not None and bpy.app.version < (4, 3, 0)):
        code = int(exitstatus)
        atexit.register(lambda: (sys.stdout.flush(), sys.stderr.flush(), os._exit(code)))


@pytest.fixture(scope="session")
def cli_blends(tmp_path_factory) -> dict:
    """The command-line tests' input files (``cli_blends.make_cli_blends``), built once per session."""
    from cli_blends import make_cli_blends

    return make_cli_blends(tmp_path_factory.mktemp("cli_blends"))
