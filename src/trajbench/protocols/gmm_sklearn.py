"""sklearn reference fits for AMD/AMV, in a module without torch: the process-pool workers
of ``amd_backend = "sklearn"`` import only this, numpy and sklearn."""

from __future__ import annotations

import math
import warnings

import numpy as np


def fit_groups(
    x: np.ndarray, max_components: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Social-Implicit's early-stopped BIC selection with sklearn's GaussianMixture, for
    groups x (g, N, 2); weights (g, K), means (g, K, 2), covariances (g, K, 2, 2), padded
    with zero-weight identity components."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture
    from threadpoolctl import threadpool_limits

    g = x.shape[0]
    weights = np.zeros((g, max_components))
    means = np.zeros((g, max_components, 2))
    covs = np.tile(np.eye(2), (g, max_components, 1, 1))
    # one thread per process: sklearn's k-means threads on tiny fits cost 30x under load
    with warnings.catch_warnings(), threadpool_limits(1):
        warnings.simplefilter("ignore", ConvergenceWarning)
        for i in range(g):
            best, best_bic = None, math.inf
            for k in range(1, max_components + 1):
                gm = GaussianMixture(k, covariance_type="full", random_state=seed).fit(x[i])
                bic = gm.bic(x[i])
                if bic >= best_bic:
                    break
                best, best_bic = gm, bic
            k = best.n_components
            weights[i, :k] = best.weights_
            means[i, :k] = best.means_
            covs[i, :k] = best.covariances_
    return weights, means, covs
