"""The bearing-only formation scenarios of Ch. 4: teams of single
integrators (Eq. 4.5, 4.24, 4.26) or yawing quadrotors on the simplified
model 4.6 (Eq. 4.13-4.14). One module per job: `scenario` (data), `build`
(systems and simulation), `summary`, `plots`, `library` (the built-ins)."""

from bearing_formation.diagrams.formation.build import (  # noqa: F401
    BuiltFormation,
    FormationRun,
    add_formation,
)
from bearing_formation.diagrams.formation.library import (  # noqa: F401
    FORMATION_SCENARIOS,
)
from bearing_formation.diagrams.formation.scenario import (  # noqa: F401
    FormationScenario,
)
from bearing_formation.diagrams.formation.summary import (  # noqa: F401
    summarize_formation,
)
