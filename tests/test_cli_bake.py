"""``python -m anticipation_addon bake``: the command line contract users' scripts rely on.

Good runs write OUT.blend (the original action kept byte for byte, the result active, markers, the new
threats) and the JSON report with every phase's frame; each flag the README lists is run here as a real
command and its effect checked.  The bad inputs are in ``test_cli_errors.py``.  Test files are built
from real clips with Blender's BVH importer (``cli_blends.py``).
"""

from __future__ import annotations

import json
import math
import subprocess

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from cli_blends import CMU, digest, run  # noqa: E402
from conftest import action_keys, ensure_registered, reset_blender  # noqa: E402

from anticipation_addon import compat  # noqa: E402

PHASES = ["recognize", "startle", "sustain", "impact", "return"]



def run_cli(*args) -> subprocess.CompletedProcess:
    return run("bake", *args)


def test_bake_a_threat_of_the_file_and_write_the_report(cli_blends, tmp_path):
    out, rep_path = tmp_path / "out.blend", tmp_path / "report.json"
    folder = cli_blends["threat"].parent
    inputs = digest(folder)
    proc = run_cli(cli_blends["threat"], "-o", out, "--threat", "ball", "--report", rep_path, "--no-physics")
    assert proc.returncode == 0, proc.stderr
    assert digest(folder) == inputs             # the input file is left byte for byte
    assert out.is_file()
    rep = json.loads(rep_path.read_text())
    assert rep["physics"] is False and [t["name"] for t in rep["threats"]] == ["ball"]
    t = rep["threats"][0]
    assert list(t["frames"]) == PHASES
    fps = t["fps"]
    f = t["frames"]
    assert f["impact"] == 95 and f["recognize"] == round(95 - 0.5 * fps)        # TTC 0.5 s
    assert f["recognize"] < f["startle"] < f["sustain"] < f["impact"] < f["return"]
    assert isinstance(t["balance"]["iterations"], int) and t["balance"]["iterations"] > 0
    assert set(t["timings_s"]) >= {"synthesis", "balance", "keys", "total"}
    assert all(v >= 0 for v in t["timings_s"].values())
    assert "ball" in proc.stdout and "physics: off" in proc.stdout

    # the saved file: the original action kept byte for byte (with a fake user), the result active
    ensure_registered()
    bpy.ops.wm.open_mainfile(filepath=str(cli_blends["threat"]))
    arm = bpy.data.objects[CMU]
    name = arm.animation_data.action.name
    before = action_keys(arm.animation_data.action, arm)
    bpy.ops.wm.open_mainfile(filepath=str(out))
    arm = bpy.data.objects[CMU]
    original = bpy.data.actions[name]
    assert arm.animation_data.action.name == f"{name}.ball" == t["action"]
    assert original.use_fake_user
    after = action_keys(original, arm)
    assert before.keys() == after.keys()
    assert all(np.array_equal(before[k], after[k]) for k in before)
    marks = {m.name: m.frame for m in bpy.context.scene.timeline_markers}
    assert marks == {f"ball:{p}": f[p] for p in PHASES}

    # baking the baked file again (the same --threat) bakes from the original and replaces the first
    # result: one result action, the same phases, one set of markers
    out2, rep2 = tmp_path / "again.blend", tmp_path / "again.json"
    proc = run_cli(out, "-o", out2, "--threat", "ball", "--report", rep2, "--no-physics")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(rep2.read_text())["threats"][0]["frames"] == f
    bpy.ops.wm.open_mainfile(filepath=str(out2))
    assert sorted(a.name for a in bpy.data.actions) == sorted([name, f"{name}.ball", "ball.path"])
    assert len(bpy.context.scene.timeline_markers) == len(PHASES)
    reset_blender()


def test_new_threats_are_aimed_relative_to_the_character_and_saved(cli_blends, tmp_path):
    out, rep_path = tmp_path / "new.blend", tmp_path / "new.json"
    proc = run_cli(cli_blends["clip"], "-o", out, "--armature", CMU, "--no-startle", "--report", rep_path,
                   "--new-threat", "target=head,azimuth=90,elevation=10,speed=26,size=0.5,ttc=0.5,frame=120",
                   "--new-threat", "target=chest,azimuth=0,elevation=0,speed=20,size=1,ttc=0.4,frame=400",
                   "--no-physics")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(rep_path.read_text())
    assert rep["physics"] is False and "physics: off" in proc.stdout       # --no-physics: kinematic only
    assert [t["name"] for t in rep["threats"]] == ["threat", "threat.001"]
    assert all(t["frames"]["startle"] is None for t in rep["threats"])
    assert [t["frames"]["impact"] for t in rep["threats"]] == [120, 400]
    fps = rep["threats"][1]["fps"]
    assert rep["threats"][1]["frames"]["recognize"] == round(400 - 0.4 * fps)

    ensure_registered()
    from anticipation_addon.adapters.rig_read import rig_model
    from anticipation_addon.adapters.threat_object import facing as character_facing
    from anticipation_addon.adapters.threat_object import rig_analysis

    bpy.ops.wm.open_mainfile(filepath=str(out))
    arm = bpy.data.objects[CMU]
    scene = bpy.context.scene
    a, b = bpy.data.objects["threat"], bpy.data.objects["threat.001"]
    pa, pb = a.anticipation_threat, b.anticipation_threat
    assert (pa.target_region, pa.impact_frame, pa.speed, pa.ttc) == ("head", 120, pytest.approx(26.0),
                                                                      pytest.approx(0.5))
    assert math.degrees(pa.azimuth) == pytest.approx(90.0)
    assert math.degrees(pa.elevation) == pytest.approx(10.0)
    assert (pb.target_region, pb.size, pb.mass) == ("chest", pytest.approx(1.0), pytest.approx(4.0))
    # azimuth 90 = from the character's left at the impact frame, in the original motion
    compat.assign_action(arm, bpy.data.actions[CMU])
    facing, left = character_facing(rig_analysis(arm, scene), 120)
    scene.frame_set(120)
    mpu = rig_model(arm).metres_per_unit
    head = np.array(arm.matrix_world @ arm.pose.bones["Head"].head)
    away = np.array(a.matrix_world.translation) - head
    assert away @ left * mpu > 0.15 and abs(away @ facing) * mpu < 0.1
    reset_blender()


def test_size_0_and_1_at_the_same_frame_bake_two_results_and_change_nothing_else(cli_blends, tmp_path):
    """The ends of the size range, and two threats with the same impact frame: both bake (two result
    actions in the report, the last one active), the size-0 threat is lighter, and the input file stays
    as it was."""
    folder = cli_blends["clip"].parent
    inputs = digest(folder)
    out, rep_path = tmp_path / "sizes.blend", tmp_path / "sizes.json"
    proc = run_cli(cli_blends["clip"], "-o", out, "--report", rep_path,
                   "--new-threat", "size=0,frame=200", "--new-threat", "size=1,azimuth=90,frame=200")
    assert proc.returncode == 0, proc.stderr
    assert digest(folder) == inputs
    rep = json.loads(rep_path.read_text())
    assert [t["frames"]["impact"] for t in rep["threats"]] == [200, 200]
    assert len({t["action"] for t in rep["threats"]}) == 2
    ensure_registered()
    bpy.ops.wm.open_mainfile(filepath=str(out))
    small, big = (bpy.data.objects[n].anticipation_threat for n in ("threat", "threat.001"))
    assert (small.size, big.size) == (0.0, 1.0)
    assert 0.0 < small.mass < big.mass
    assert bpy.data.objects[CMU].animation_data.action.name == rep["threats"][-1]["action"]
    reset_blender()


def test_physics_is_on_by_default_and_physics_is_a_no_op_alias(cli_blends, tmp_path):
    """Without a flag the bake simulates the impact (contact and release marked, the report's impact);
    ``--physics`` is accepted and gives the same keys."""
    keys = []
    for flag in ((), ("--physics",)):
        out, rep_path = tmp_path / "phys.blend", tmp_path / "phys.json"
        proc = run_cli(cli_blends["threat"], "-o", out, "--threat", "ball", "--report", rep_path, *flag)
        assert proc.returncode == 0, proc.stderr
        rep = json.loads(rep_path.read_text())
        t = rep["threats"][0]
        assert rep["physics"] is True and t["physics"] is True and "physics: off" not in proc.stdout
        assert t["impact"]["contact_frame"] is not None and t["impact"]["transition"] == "return"
        ensure_registered()
        bpy.ops.wm.open_mainfile(filepath=str(out))
        marks = {m.name for m in bpy.context.scene.timeline_markers}
        assert {"ball:contact", "ball:release"} <= marks
        arm = bpy.data.objects[CMU]
        keys.append(action_keys(arm.animation_data.action, arm))
    assert keys[0].keys() == keys[1].keys() and all(np.array_equal(keys[0][k], keys[1][k]) for k in keys[0])
    reset_blender()


def test_a_reaction_library_is_chosen_by_name(addon, tmp_path):
    """``--reaction-library NAME`` (``auto`` by default with a library): a size-1 ball (4 kg) at 30 m/s
    goes into the library made of two segments of the clip's own action (same rig; ``../shared/mocap``
    has no fall clip), the report says which frame of which action, the saved file has the
    ``:reaction`` marker and the library's actions unchanged."""
    from conftest import import_clip
    from test_reaction import SEGMENTS, STOP, segment

    arm = import_clip(STOP)
    arm_name = arm.name
    source = arm.animation_data.action
    for name, span in SEGMENTS.items():
        segment(source, arm, name, *span, library="falls")
    before = {n: action_keys(bpy.data.actions[n], arm) for n in SEGMENTS}
    src = tmp_path / "lib.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(src))
    out, rep_path = tmp_path / "out.blend", tmp_path / "rep.json"
    proc = run_cli(src, "-o", out, "--new-threat", "size=1,speed=30,frame=250", "--reaction-library", "falls",
                   "--report", rep_path)
    assert proc.returncode == 0, proc.stderr
    imp = json.loads(rep_path.read_text())["threats"][0]["impact"]
    assert imp["transition"] == "reaction" and imp["reaction"]["action"] in SEGMENTS, imp
    assert "into the reaction" in proc.stdout
    bpy.ops.wm.open_mainfile(filepath=str(out))
    arm = bpy.data.objects[arm_name]
    marks = {m.name: m.frame for m in bpy.context.scene.timeline_markers}
    assert marks["threat:reaction"] == imp["release_frame"] + imp["reaction"]["blend_frames"] + 1
    for n, keys in before.items():
        now = action_keys(bpy.data.actions[n], arm)
        assert now.keys() == keys.keys() and all(np.array_equal(now[k], v) for k, v in keys.items())
    reset_blender()
