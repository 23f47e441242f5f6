"""``python -m anticipation_addon ...``: the headless command line (see :mod:`.cli`)."""

import sys

from .cli import main

sys.exit(main(sys.argv[1:]))
