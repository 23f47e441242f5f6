"""``python -m anticipation_addon ...``: the headless command line (see :mod:`.cli`)."""

import os
import sys

from .cli import main

code = main(sys.argv[1:])
sys.stdout.flush()
sys.stderr.flush()
import bpy  # noqa: E402  (already imported by the command)

if bpy.app.version < (4, 3, 0):
    # The bpy 4.2 module crashes in its own teardown once a property with a Python callback (an
    # update or poll function) has been registered, after all the work is done: leave without it.
    os._exit(code)
sys.exit(code)
