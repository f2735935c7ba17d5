"""The paper's parameter-selection experiments (Sec. 4-5, Figs. 4-8), disconnectivity graphs and plots.

- :mod:`.distances`: pairwise distances and the uniqueness tolerance ``tol`` (Fig. 4)
- :mod:`.basin`: return fraction against perturbation distance and ``dist_ext`` (Fig. 5)
- :mod:`.saddle_counts`: distinct saddles against strings sent and ``n_strings`` (Figs. 6-8)
- :mod:`.disconnectivity`, :mod:`.network`: landscape graphs (data) ; :mod:`.figures`: matplotlib drawing
"""

from .basin import BasinRadiusAnalysis, analyze_basin_curves, basin_radius_analysis, return_fractions
from .disconnectivity import DisconnectivityTree, disconnectivity_tree, draw_disconnectivity, merge_energies
from .distances import find_gap, log_histogram, pairwise_distances, suggest_tol
from .knee import find_knee
from .network import minima_graph, network_layout, path_profile
from .saddle_counts import MinimumAttempts, analyze_saddle_counts, expected_unique_counts, unique_counts

__all__ = [
    "BasinRadiusAnalysis", "analyze_basin_curves", "basin_radius_analysis", "return_fractions",
    "DisconnectivityTree", "disconnectivity_tree", "draw_disconnectivity", "merge_energies",
    "find_gap", "log_histogram", "pairwise_distances", "suggest_tol", "find_knee",
    "minima_graph", "network_layout", "path_profile",
    "MinimumAttempts", "analyze_saddle_counts", "expected_unique_counts", "unique_counts",
]
