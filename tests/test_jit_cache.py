"""shared.jit_cache: a cached numba caller is recompiled after a callee's module changes."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from shared.jit_cache import cache_dirs, drop_stale, module_files

REPO = Path(__file__).resolve().parent.parent

CALLEE = """
from numba import njit

@njit(cache=True)
def f():
    return {value}
"""

CALLER = """
{check}
from numba import njit
import callee

@njit(cache=True)
def g():
    return callee.f() * 10
"""

CHECK = ("from shared.jit_cache import drop_stale\n"
         "drop_stale(__file__, [__import__('pathlib').Path(__file__).with_name('callee.py')])")


def _g(folder: Path) -> int:
    """g() in a fresh interpreter (so numba loads whatever its cache holds)."""
    env = {**os.environ, "PYTHONPATH": f"{folder}{os.pathsep}{REPO}"}
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    out = subprocess.run([sys.executable, "-c", "import caller; print(caller.g())"],
                         cwd=folder, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return int(out.stdout.split()[-1])


def _edit_callee(folder: Path, value: int) -> None:
    path = folder / "callee.py"
    path.write_text(textwrap.dedent(CALLEE.format(value=value)))
    # mtime strictly after every cache file written so far (coarse file-system clocks)
    later = time.time() + 5
    os.utime(path, (later, later))


@pytest.mark.parametrize("with_check", [False, True])
def test_caller_cache_follows_the_callee(tmp_path: Path, with_check: bool) -> None:
    (tmp_path / "caller.py").write_text(CALLER.format(check=CHECK if with_check else ""))
    _edit_callee(tmp_path, 1)
    os.utime(tmp_path / "callee.py", (time.time() - 60, time.time() - 60))
    assert _g(tmp_path) == 10
    assert _g(tmp_path) == 10                   # from the cache
    assert list((tmp_path / "__pycache__").glob("caller.*.nbc"))
    _edit_callee(tmp_path, 2)
    # numba alone keeps the old callee inside the caller's cache; the check drops it
    assert _g(tmp_path) == (20 if with_check else 10)


def test_drop_stale_leaves_a_current_cache(tmp_path: Path) -> None:
    src = tmp_path / "mod.py"
    dep = tmp_path / "dep.py"
    src.write_text("")
    dep.write_text("")
    cache = tmp_path / "__pycache__"
    cache.mkdir()
    files = [cache / "mod.f-3.py311.nbi", cache / "mod.f-3.py311.1.nbc"]
    for f in files:
        f.write_bytes(b"x")
    old = time.time() - 100
    os.utime(dep, (old, old))
    assert drop_stale(src, [dep]) == 0 and all(f.exists() for f in files)
    new = time.time() + 100
    os.utime(dep, (new, new))
    assert drop_stale(src, [dep]) == 2 and not any(f.exists() for f in files)
    assert drop_stale(src, [dep]) == 0          # nothing left to drop


def test_cache_dirs_and_module_files(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    dirs = cache_dirs(REPO / "tools" / "loop_kernel.py")
    assert dirs[0] == REPO / "tools" / "__pycache__"
    assert dirs[1].is_relative_to(tmp_path) and dirs[1].name == "tools"
    (path,) = module_files("companion.core_kernels")
    assert path == REPO / "companion" / "core_kernels.py"
    with pytest.raises(ImportError):
        module_files("no_such_module_here")
