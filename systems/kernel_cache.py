"""Numba's on-disk cache of the package's kernels, kept consistent.

Numba keys a cached kernel to its own source file only, so a kernel that
calls (and so compiles in) a kernel of another file keeps the old code
after that other file changes. The package's kernel files call into each
other (the followers' models into `mpc/kernels.py`, their problem
building into `mpc/clearance.py` and the unicycle model, the attitude
law into the quadrotor's), so they are treated as one unit: when any of
them is newer than the oldest cache index of any of them, every cache
entry of theirs is dropped, once per process and before a kernel is
loaded, and numba compiles again. This only matters in a source checkout
being edited (an installed package does not change); it looks at the
in-tree caches (`__pycache__` beside each file, numba's default where the
package is writable), not at a ``NUMBA_CACHE_DIR``.
"""

import os

_ROOT = os.path.dirname(os.path.abspath(__file__))
#: The files whose cached kernels compile in kernels of each other.
KERNEL_FILES = tuple(os.path.join(_ROOT, *name.split("/")) for name in (
    "quadrotor.py", "tracking.py", "mpc/kernels.py", "mpc/clearance.py",
    "mpc/follower_inputs.py", "mpc/quadrotor_follower.py",
    "mpc/rk4_generated.py", "mpc/unicycle_follower.py",
    "mpc/single_shooting.py"))
_checked = False


def cache_entries(files=KERNEL_FILES):
    """The numba cache files (index .nbi, data .nbc) of `files`."""
    entries = []
    for path in files:
        folder = os.path.join(os.path.dirname(path), "__pycache__")
        stem = os.path.splitext(os.path.basename(path))[0] + "."
        try:
            names = os.listdir(folder)
        except FileNotFoundError:
            continue
        entries += [os.path.join(folder, name) for name in names
                    if name.startswith(stem)
                    and name.endswith((".nbi", ".nbc"))]
    return entries


def drop_stale_entries(files=KERNEL_FILES):
    """Removes every cache entry of `files` when one of them is newer than
    the oldest index; returns the number of entries removed."""
    entries = cache_entries(files)
    indices = [entry for entry in entries if entry.endswith(".nbi")]
    try:
        oldest = min(os.stat(entry).st_mtime for entry in indices)
    except (ValueError, FileNotFoundError):  # none, or another process's
        return 0
    if max(os.stat(path).st_mtime for path in files) <= oldest:
        return 0
    removed = 0
    for entry in entries:
        try:
            os.remove(entry)
            removed += 1
        except FileNotFoundError:  # removed by a parallel process
            pass
    return removed


def check_once():
    """`drop_stale_entries` the first time it is called in a process."""
    global _checked
    if not _checked:
        _checked = True
        drop_stale_entries()
