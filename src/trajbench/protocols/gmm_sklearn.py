"""sklearn reference fits for AMD/AMV, in a module without torch: the process-pool workers
of ``amd_backend = "sklearn"`` import only this, numpy and sklearn."""

from __future__ import annotations

import warnings

import numpy as np


def fit_groups(
    x: np.ndarray,
    max_components: int,
    starts: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
) -> tuple[list[tuple[np.ndarray, np.ndarray, np.ndarray]], np.ndarray]:
    """Social-Implicit's early-stopped BIC search with sklearn's GaussianMixture, for
    groups x (g, N, 2), in float64: the k-component fits, k = 1..max_components, as
    (weights (g, k), means (g, k, 2), covariances (g, k, 2, 2)) (zero-weight identity
    components where a fit was not run), and the BICs (g, K) (NaN where not run).

    As in ``amd.fit_best_gmm`` the k + 1 fit runs only while the BIC strictly dropped
    from k - 1 to k; the caller picks the fit (``amd.selection_probabilities``).
    ``starts[k - 2]`` = (weights, means, precisions) is the deterministic start of the
    k-component fits (``amd.initial_params``); k = 1 needs none. With a given start
    sklearn's k-means (and its random_state) plays no part."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture
    from threadpoolctl import threadpool_limits

    g = x.shape[0]
    fits = [
        (np.zeros((g, k)), np.zeros((g, k, 2)), np.tile(np.eye(2), (g, k, 1, 1)))
        for k in range(1, max_components + 1)
    ]
    bics = np.full((g, max_components), np.nan)
    # one thread per process: sklearn's k-means threads on tiny fits cost 30x under load
    with warnings.catch_warnings(), threadpool_limits(1):
        warnings.simplefilter("ignore", ConvergenceWarning)
        for i in range(g):
            for k in range(1, max_components + 1):
                init = {}
                if k > 1:
                    w, m, p = (a[i] for a in starts[k - 2])
                    init = {"weights_init": w, "means_init": m, "precisions_init": p}
                gm = GaussianMixture(k, covariance_type="full", random_state=0, **init)
                gm.fit(x[i])
                bics[i, k - 1] = gm.bic(x[i])
                fits[k - 1][0][i], fits[k - 1][1][i] = gm.weights_, gm.means_
                fits[k - 1][2][i] = gm.covariances_
                if k > 1 and not bics[i, k - 1] < bics[i, k - 2]:
                    break
    return fits, bics
