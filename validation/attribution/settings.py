"""What the attribution searches with and what it returns: the candidate library, the relevance gates, the search
settings and the result."""

from __future__ import annotations


from dataclasses import dataclass, field

import numpy as np

from sim.effects import EFFECTS


#: Every effect of the library.
ALL = tuple(EFFECTS)


@dataclass(frozen=True)
class Relevance:
    """Practical relevance on top of statistical significance: at high SNR thousands of pixels make a
    physically negligible difference "significant". Zero: significance alone decides."""

    min_rel_gain: float = 0.0   #: fraction of the weighted residual an effect must explain
    min_contrast: float = 0.0   #: fraction of the local signal a missing object must differ by from its scene
    min_area_px: float = 0.0    #: pixels a missing object must cover (resolved, not a sub-pixel edge)
    min_sigma: float = 0.0      #: whitened noise sigmas (RMS over its pixels and bands) it must stand out by
    min_material_px: float = 0.0  #: pixels a material must cover at least half for its change to be fitted


@dataclass(frozen=True)
class SearchSettings:
    """How the forward search chooses effects (``attribute``)."""

    bic_threshold: float = 10.0   #: delta BIC an effect (or a blob) must exceed
    min_chi2_gain: float = 0.002  #: chi2/dof an effect must remove
    max_effects: int = 6
    stop_at_noise: bool = True    #: stop once chi2/dof is within 3 sigma of 1 (off: every candidate is tried)
    edge_lines: int = 0           #: open lines at each end of the open block left out of the fit
    workers: int = 0              #: threads fitting a round's candidates side by side (0: the CPU count)
    #: A Dask scheduler's address (``tcp://HOST:PORT``) whose workers fit a round's candidates instead of
    #: local threads; None: here.
    scheduler: str | None = None
    relevance: Relevance = field(default_factory=Relevance)


_LAGS = 8


_Z95 = 1.959963984540054


@dataclass
class AttributionResult:
    effects: list                 #: [Finding] in the order chosen
    unexplained: dict             #: {flag: bool, description: str}
    model_counts_after: np.ndarray  #: the synthetic with the chosen effects (and blobs) applied
    chi2_dof_before: float
    chi2_dof_after: float
    diagnostics: dict = field(default_factory=dict)
    objects: list = field(default_factory=list)  #: a sim.object_patch.ObjectPatch per missing_object entry

    def to_dict(self) -> dict:
        """Everything but the cube, JSON-able."""
        return {"effects": [e.to_json() for e in self.effects], "unexplained": self.unexplained,
                "chi2_dof_before": self.chi2_dof_before, "chi2_dof_after": self.chi2_dof_after,
                "diagnostics": self.diagnostics}
