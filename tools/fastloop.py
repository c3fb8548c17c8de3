"""``python -m tools.fastloop``: the old name of ``python -m tools.inprocess`` (a thin alias).

The in-process engine is :mod:`tools.inprocess` (one compiled loop); this module only keeps
the command name working.
"""

from __future__ import annotations

import sys
from typing import Sequence

from tools.inprocess import main as _main


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tools.inprocess`` under the name ``python -m tools.fastloop``."""
    return _main(argv, prog="python -m tools.fastloop")


if __name__ == "__main__":
    sys.exit(main())
