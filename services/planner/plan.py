"""What a planner returns, whichever family produced it (global grid search or local heuristic)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from services.planner.search import l1_deg, max_joint_deg

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PlanResult:
    """A collision-free path through a task's configurations.

    Args:
        path_deg: via points (n, 3), START first, GOAL last; straight segments between them.
        task_points: index into `path_deg` of each task configuration (START, via points, GOAL).
        raw_deg: the path before post-processing (grid nodes, or the local planner's locus).
        timings_ms: where the time went ("search", "smoothing", ...).
        expanded: search expansions (0 for the local planner).
    """

    path_deg: FloatArray
    task_points: tuple[int, ...]
    raw_deg: FloatArray
    timings_ms: dict[str, float] = field(default_factory=dict)
    expanded: int = 0

    @property
    def l1_deg(self) -> float:
        """Total joint movement Σ|Δθ| (§1.6), degrees."""
        return l1_deg(self.path_deg)

    @property
    def max_joint_deg(self) -> float:
        """Σ over segments of the largest joint move (§6.2), degrees."""
        return max_joint_deg(self.path_deg)
