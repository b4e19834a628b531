"""Numba's cache of kernels that call kernels of other files."""

import os
import subprocess
import sys
import textwrap
import time

from bearing_formation.systems import kernel_cache


def _write(path, text, mtime):
    with open(path, "w") as f:
        f.write(textwrap.dedent(text))
    os.utime(path, (mtime, mtime))


def _run(folder, drop):
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(folder)!r})
        from bearing_formation.systems import kernel_cache
        if {drop}:
            kernel_cache.drop_stale_entries(
                [{str(folder / 'a.py')!r}, {str(folder / 'b.py')!r}])
        import b
        print(b.g(0))
    """)
    out = subprocess.run([sys.executable, "-c", code], check=True,
                         capture_output=True, text=True)
    return out.stdout.strip()


def test_a_callee_edited_in_another_file_is_compiled_again(tmp_path):
    files = [str(tmp_path / "a.py"), str(tmp_path / "b.py")]
    now = time.time()
    _write(tmp_path / "a.py", """
        from numba import njit
        @njit(cache=True)
        def f(x):
            return x + 1.0
        """, now - 2000)
    _write(tmp_path / "b.py", """
        from numba import njit
        from a import f
        @njit(cache=True)
        def g(x):
            return f(x) * 2.0
        """, now - 2000)
    assert _run(tmp_path, False) == "2.0"
    for entry in kernel_cache.cache_entries(files):  # written long ago
        os.utime(entry, (now - 1000, now - 1000))
    # f changes; g's cache entry (keyed to b.py only) still holds the old f.
    _write(tmp_path / "a.py", """
        from numba import njit
        @njit(cache=True)
        def f(x):
            return x + 5.0
        """, now - 10)
    assert _run(tmp_path, False) == "2.0"  # numba alone: stale
    assert _run(tmp_path, True) == "10.0"
    # Nothing newer now: the fresh entries stay.
    entries = kernel_cache.cache_entries(files)
    assert entries
    assert kernel_cache.drop_stale_entries(files) == 0
    assert sorted(entries) == sorted(kernel_cache.cache_entries(files))


def test_files_without_caches_drop_nothing(tmp_path):
    _write(tmp_path / "c.py", "x = 1\n", 1_000_000)
    assert kernel_cache.drop_stale_entries([str(tmp_path / "c.py")]) == 0


def test_the_package_kernel_files_exist():
    missing = [path for path in kernel_cache.KERNEL_FILES
               if not os.path.exists(path)]
    assert not missing


def test_every_cached_kernel_file_is_in_the_unit():
    root = os.path.dirname(os.path.dirname(os.path.abspath(
        kernel_cache.__file__)))
    cached = []
    for package in ("systems", "diagrams"):  # the package's sources
        for folder, _, names in os.walk(os.path.join(root, package)):
            for name in names:
                path = os.path.join(folder, name)
                if name.endswith(".py"):
                    with open(path) as f:
                        if "cache=True" in f.read():
                            cached.append(path)
    assert cached
    unit = set(map(os.path.normpath, kernel_cache.KERNEL_FILES))
    assert set(map(os.path.normpath, cached)) <= unit
