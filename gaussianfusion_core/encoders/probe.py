"""A linear probe of a frozen embedding: how much of the ground-truth classes a logistic regression
reads from it, on spatially blocked folds (no block is in both the fit and the score).

The tile's xy extent is cut into ``block`` × ``block`` cells, the cells dealt at random (seeded)
into ``folds`` folds; each fold is scored by a probe fitted on the others (``sample`` points of the
classes in ``classes`` at most, standardised columns, scikit-learn's ``LogisticRegression``), and
mIoU is the mean over classes of |predicted ∩ true| / |predicted ∪ true| over all folds' predictions.
"""

from __future__ import annotations

import numpy as np

from gaussianfusion_core.errors import InputError
from gaussianfusion_core.threads import blas_threads

ASPRS_PROBE_CLASSES = (2, 3, 4, 5, 6)  # ground, low / medium / high vegetation, building


@blas_threads()
def probe_miou(values: np.ndarray, xyz: np.ndarray, classes: np.ndarray, classes_kept=ASPRS_PROBE_CLASSES,
               block: float = 12.5, folds: int = 4, sample: int = 20_000, seed: int = 0) -> float:
    """mIoU of a logistic-regression probe on ``values`` (N, F) over spatially blocked folds (on
    ``threads.BLAS_THREADS`` threads: their count changes the figures)."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    import warnings

    from sklearn.exceptions import ConvergenceWarning

    warnings.filterwarnings("ignore", category=ConvergenceWarning)
    rng = np.random.default_rng(seed)
    kept = np.flatnonzero(np.isin(classes, classes_kept))
    if len(kept) < folds * 10:
        raise InputError(None, f"only {len(kept)} points of classes {classes_kept}: nothing to probe")
    kept = np.sort(rng.choice(kept, min(sample, len(kept)), replace=False))
    cells = np.floor((xyz[kept, :2] - xyz[kept, :2].min(axis=0)) / block).astype(np.int64)
    _, cell = np.unique(cells, axis=0, return_inverse=True)
    fold_of_cell = rng.permutation(cell.max() + 1) % folds
    fold = fold_of_cell[cell.ravel()]
    truth, predicted = classes[kept], np.full(len(kept), -1)
    for held in range(folds):
        fit, score = fold != held, fold == held
        if not score.any() or len(np.unique(truth[fit])) < 2:
            continue
        scaler = StandardScaler().fit(values[kept][fit])
        model = LogisticRegression(max_iter=300).fit(scaler.transform(values[kept][fit]), truth[fit])
        predicted[score] = model.predict(scaler.transform(values[kept][score]))
    scored = predicted >= 0
    ious = [np.sum((predicted == c) & (truth == c) & scored) / max(1, np.sum(((predicted == c) | (truth == c)) & scored))
            for c in np.unique(truth)]
    return float(np.mean(ious))
