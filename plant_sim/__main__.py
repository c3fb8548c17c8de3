"""``python -m plant_sim``: see :mod:`plant_sim.cli`."""

import sys

from plant_sim.cli import main

sys.exit(main())
