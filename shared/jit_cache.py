"""Drop numba's cached machine code when a module it was compiled against has changed.

numba's ``cache=True`` keys a cached function on its own source file only: a compiled
function that calls a kernel of *another* module keeps that kernel's old code in its cache
after the other module is edited (numba's documented limitation, "cache invalidation").  A
module whose compiled functions call kernels of other modules calls :func:`drop_stale` at
import, before numba loads anything, naming the source files its compiled code depends
on; if one of them is newer than the oldest of the module's cache files, they are all
deleted and numba compiles afresh.  A clean checkout has no cache, so this only matters on a
developer's machine -- where a stale cache would silently run old arithmetic.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Iterable

log = logging.getLogger(__name__)


def cache_dirs(module_file: str | Path) -> list[Path]:
    """Where numba keeps the cache of the functions of ``module_file``.

    The ``__pycache__`` folder next to the source (numba's default), and the mirrored
    folder under ``NUMBA_CACHE_DIR`` when that is set (numba's user-provided locator).
    """
    src = Path(module_file).resolve()
    dirs = [src.parent / "__pycache__"]
    root = os.environ.get("NUMBA_CACHE_DIR")
    if root:
        dirs.append(Path(root) / src.parent.relative_to(src.parent.anchor))
    return dirs


def drop_stale(module_file: str | Path, depends_on: Iterable[str | Path]) -> int:
    """Delete the numba cache of ``module_file`` if a file in ``depends_on`` is newer.

    Parameters
    ----------
    module_file : the module's ``__file__``.
    depends_on : source files whose compiled functions the module's compiled functions call
        (their code is inside the module's cache).

    Returns the number of cache files deleted (0: the cache is current or absent).
    """
    stem = Path(module_file).stem
    files = [f for d in cache_dirs(module_file) if d.is_dir()
             for f in d.glob(f"{stem}.*.nb[ic]")]
    if not files:
        return 0
    try:
        newest = max(Path(p).stat().st_mtime for p in depends_on)
        oldest = min(f.stat().st_mtime for f in files)
    except (OSError, ValueError):   # a file vanished meanwhile (another process), or no deps
        return 0
    if newest <= oldest:
        return 0
    n = 0
    for f in files:
        try:
            f.unlink()
            n += 1
        except OSError:            # deleted by a concurrent process, or read-only
            pass
    log.info("numba cache of %s dropped (%d files): a module it calls changed", stem, n)
    return n


def module_files(*names: str) -> list[Path]:
    """Source files of importable modules, found without importing them."""
    from importlib.util import find_spec

    out = []
    for name in names:
        spec = find_spec(name)
        if spec is None or spec.origin is None:
            raise ImportError(f"no source file for module {name!r}")
        out.append(Path(spec.origin))
    return out
