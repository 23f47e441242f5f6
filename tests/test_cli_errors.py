"""The command line's bad-input matrix: every case runs the real command (``python -m anticipation_addon``
in a new process) and must give exactly one line on stderr (every line is counted, none filtered), a
non-zero exit, the user's files byte for byte as they were (their SHA-256) and no output file.

Outputs go to a fresh folder holding one regular file ``afile``: a path under it (``afile/out.blend``)
cannot be written by anyone, root included, which is how a read-only output is tested here.
"""

from __future__ import annotations

import pytest

pytest.importorskip("bpy")

from cli_blends import CMU, digest, run, stderr_lines  # noqa: E402

#: (command line, text the one error line must contain).  ``{clip}``, ``{threat}``... are the session's
#: test files (see ``cli_blends.make_cli_blends``), ``{tmp}`` the case's output folder.
CASES: dict[str, tuple[str, str]] = {
    # the command line itself (argparse)
    "no command": ("", "the following arguments are required: command"),
    "unknown command": ("frob {clip}", "invalid choice: 'frob'"),
    "bake without -o": ("bake {threat}", "the following arguments are required: -o/--output"),
    "bake unknown option": ("bake {threat} -o {tmp}/out.blend --colour red", "unrecognized arguments"),
    "figure4 --cell big": ("figure4 {clip} -o {tmp}/f.png --cell big", "expected WIDTHxHEIGHT"),
    "figure4 --cell too small": ("figure4 {clip} -o {tmp}/f.png --cell 8x8", "32-2000 pixels"),
    # the input file
    "missing input": ("bake {tmp}/nope.blend -o {tmp}/out.blend", "no such file"),
    "input is a folder": ("rig {tmp}", "is a folder"),
    "file name too long": ("bake {threat} -o {tmp}/%s.blend" % ("x" * 300), "File name too long"),
    "input is not a .blend": ("bake {notblend} -o {tmp}/out.blend", "cannot open"),
    # the outputs: refused before anything is read or written
    "-o is the input": ("bake {threat} -o {threat}", "threat_baked.blend) so that the input is kept"),
    "-o not named .blend": ("bake {threat} -o {tmp}/out.txt", "must be named *.blend"),
    "-o in a missing folder": ("bake {threat} -o {tmp}/no/out.blend", "does not exist"),
    "-o read-only (under a file)": ("bake {threat} -o {tmp}/afile/out.blend", "is a file, not a folder"),
    "-o is a folder": ("bake {threat} -o {tmp}", "must be named *.blend"),
    "--report read-only": ("bake {threat} -o {tmp}/out.blend --report {tmp}/afile/r.json",
                           "is a file, not a folder"),
    "--report missing folder": ("bake {threat} -o {tmp}/out.blend --report {tmp}/no/r.json",
                                "does not exist"),
    "--report is the input": ("bake {threat} -o {tmp}/out.blend --report {threat}", "is also the input"),
    "--report is the output": ("bake {threat} -o {tmp}/out.blend --report {tmp}/out.blend",
                               "is also the output file"),
    "rig --json missing folder": ("rig {clip} --json {tmp}/no/rig.json", "does not exist"),
    "rig --json is the input": ("rig {clip} --json {clip}", "is also the input file"),
    "pose --json read-only": ("pose {threat} --json {tmp}/afile/pose.json", "is a file, not a folder"),
    "pose --json is the input": ("pose {threat} --json {threat}", "is also the input file"),
    "figure4 -o not a .png": ("figure4 {clip} -o {tmp}/f.jpg", "must be named *.png"),
    "figure4 -o read-only": ("figure4 {clip} -o {tmp}/afile/f.png", "is a file, not a folder"),
    # the armature
    "no armature": ("bake {none} -o {tmp}/out.blend", "the file has no armature"),
    "two armatures": ("bake {two} -o {tmp}/out.blend", "2 armatures"),
    "unknown armature": ("bake {threat} -o {tmp}/out.blend --armature Bob", "no object named 'Bob'"),
    "--armature not an armature": ("rig {threat} --armature ball", "'ball' is not an armature"),
    "armature without an action": ("bake {noaction} -o {tmp}/out.blend --new-threat frame=50",
                                   "has no action"),
    "rig: armature without an action": ("rig {noaction}", "not a humanoid"),
    "only NLA strips": ("bake {nla} -o {tmp}/out.blend --new-threat frame=200", "only NLA strips"),
    "non-humanoid rig": ("bake {tail} -o {tmp}/out.blend --new-threat frame=50", "cannot aim the new threat"),
    "rig: non-humanoid": ("rig {tail}", "not a humanoid"),
    # the threats
    "no threat": ("bake {clip} -o {tmp}/out.blend", "add one with Add Threat"),
    "pose: no threat": ("pose {clip}", "add one with Add Threat"),
    "unknown threat": ("bake {threat} -o {tmp}/out.blend --threat nope", "no threat named 'nope'"),
    "not a threat": ("bake {threat} -o {tmp}/out.blend --threat " + CMU, "is not a threat"),
    "pose: not a threat": ("pose {threat} --threat " + CMU, "is not a threat"),
    "new-threat empty": ("bake {clip} -o {tmp}/out.blend --new-threat ,", "give KEY=VALUE pairs"),
    "new-threat not KEY=VALUE": ("bake {clip} -o {tmp}/out.blend --new-threat frame", "is not KEY=VALUE"),
    "new-threat unknown key": ("bake {clip} -o {tmp}/out.blend --new-threat frame=95,colour=red",
                               "unknown key 'colour'"),
    "new-threat key twice": ("bake {clip} -o {tmp}/out.blend --new-threat frame=95,frame=96",
                             "frame is given twice"),
    "new-threat no frame": ("bake {clip} -o {tmp}/out.blend --new-threat target=head", "frame=N"),
    "new-threat fractional frame": ("bake {clip} -o {tmp}/out.blend --new-threat frame=95.5",
                                    "whole frame"),
    "new-threat bad target": ("bake {clip} -o {tmp}/out.blend --new-threat target=foot,frame=95",
                              "target='foot'"),
    "new-threat not a number": ("bake {clip} -o {tmp}/out.blend --new-threat azimuth=left,frame=95",
                                "azimuth='left' is not a number"),
    "new-threat nan": ("bake {clip} -o {tmp}/out.blend --new-threat speed=nan,frame=95",
                       "not a finite number"),
    "zero speed": ("bake {clip} -o {tmp}/out.blend --new-threat speed=0,frame=200", "speed=0 is outside"),
    "huge speed": ("bake {clip} -o {tmp}/out.blend --new-threat speed=1e6,frame=200",
                   "speed=1e6 is outside"),
    "size above 1": ("bake {clip} -o {tmp}/out.blend --new-threat size=2,frame=200", "size=2 is outside"),
    "negative size": ("bake {clip} -o {tmp}/out.blend --new-threat size=-0.1,frame=200",
                      "size=-0.1 is outside"),
    "zero TTC": ("bake {clip} -o {tmp}/out.blend --new-threat ttc=0,frame=200", "ttc=0 is outside"),
    "elevation past vertical": ("bake {clip} -o {tmp}/out.blend --new-threat elevation=100,frame=200",
                                "elevation=100 is outside"),
    "impact outside the clip": ("bake {clip} -o {tmp}/out.blend --new-threat frame=5000",
                                "frame=5000 is outside the clip"),
    "impact at the clip's start": ("bake {clip} -o {tmp}/out.blend --new-threat frame=1",
                                   "after the clip's start"),
    "TTC longer than the lead time": ("bake {clip} -o {tmp}/out.blend --new-threat frame=100,ttc=1",
                                      "leaves only 0.825 s after the clip's start"),
    # the physics (on by default) and the reaction library
    "--physics and --no-physics": ("bake {threat} -o {tmp}/out.blend --physics --no-physics", "contradict"),
    "--no-physics with --transition": ("bake {threat} -o {tmp}/out.blend --no-physics --transition auto",
                                       "--transition needs the physics, which --no-physics turns off"),
    "search without a library": ("bake {threat} -o {tmp}/out.blend --transition search",
                                 "--transition search needs --reaction-library NAME"),
    "a library naming no action": ("bake {threat} -o {tmp}/out.blend --reaction-library falls",
                                   "no action is in the reaction library 'falls'"),
    "negative impulse threshold": ("bake {threat} -o {tmp}/out.blend --reaction-library falls "
                                   "--impulse-threshold -1", "--impulse-threshold -1 must be >= 0 N s"),
}


@pytest.fixture(scope="module")
def inputs(cli_blends):
    """The session's test files and their bytes' hashes, taken before any case runs."""
    folder = next(iter(cli_blends.values())).parent
    return cli_blends, folder, digest(folder)


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_is_one_line_a_non_zero_exit_and_nothing_written(inputs, tmp_path, case):
    files, folder, before = inputs
    (tmp_path / "afile").write_text("a regular file: nothing can be created under it\n")
    ours = digest(tmp_path)
    line, message = CASES[case]
    args = line.format(tmp=tmp_path, **files).split()
    proc = run(*args)
    lines = stderr_lines(proc)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert len(lines) == 1, proc.stderr[-2000:]
    assert lines[0].startswith(("anticipation: error: ", "anticipation ")) and ": error: " in lines[0]
    assert message in lines[0], lines[0]
    assert digest(folder) == before, "an input file changed"
    assert digest(tmp_path) == ours, "something was written"


def test_argument_errors_point_to_help_and_help_still_shows_usage():
    proc = run("bake", "--help")
    assert proc.returncode == 0 and proc.stdout.startswith("usage: anticipation bake") and not proc.stderr
    err = run("bake")
    assert stderr_lines(err) == ["anticipation bake: error: the following arguments are required: blend, "
                                 "-o/--output (see --help)"]


def test_a_failed_save_leaves_neither_the_blend_nor_the_report(inputs, tmp_path):
    """Blender's save refusing (here made to raise as it does on a full disk) after the bake worked: the
    report, already written to a hidden file beside its destination, is removed again."""
    files, folder, before = inputs
    prelude = ("import bpy\n"
               "class Wm:\n"
               "    def __getattr__(self, name, wm=bpy.ops.wm):\n"
               "        return getattr(wm, name)\n"
               "    def save_as_mainfile(self, **kw):\n"
               "        raise RuntimeError('Error: Cannot open file for writing: No space left on device')\n"
               "bpy.ops.wm = Wm()\n")
    proc = run("bake", files["threat"], "-o", tmp_path / "out.blend", "--report", tmp_path / "r.json",
               prelude=prelude)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert stderr_lines(proc) == [f"anticipation: error: cannot write the output file {tmp_path}/out.blend: "
                                  "Cannot open file for writing: No space left on device"]
    assert digest(tmp_path) == {}
    assert digest(folder) == before
