"""bearing-formation: Drake systems and diagrams for bearing-only
leader-follower formations of quadrotors and unicycles with model predictive
control.

Everything installs under this one root: `bearing_formation.systems` (the
Drake systems and their maths) and `bearing_formation.diagrams` (scenarios,
builders, metrics and the `formation` command).
"""

__version__ = "0.1.0"
