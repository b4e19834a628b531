"""Drake LeafSystems (and the maths they need) for bearing-only formations.

One family of systems per module; nothing here knows about scenarios, files
or the command line (that is `diagrams`).
"""

# Before any kernel loads numba's cache: drop entries stale across files.
from bearing_formation.systems import kernel_cache as _kernel_cache  # noqa: E402

_kernel_cache.check_once()
