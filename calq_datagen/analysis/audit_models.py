"""Small cross-validated regressors for the leak audit: how well the nuisances alone predict a
label (numpy only).

Two models, each scored by K-fold cross-validation (fixed folds, seed 0) as ``sigma``, the
standard deviation of the held-out prediction error (as ``calq-train eval`` defines sigma):

- ``ridge``: ridge regression on the standardised nuisances and their degree-2 products
  (squares and pairwise products), the features standardised on each training fold; the
  penalty is the best of :data:`RIDGE_PENALTIES`.
- ``knn``: the mean label of the ``k`` nearest training samples in the standardised nuisance
  space (Euclidean); ``k`` is the best of :data:`KNN_NEIGHBOURS`.

A model that learnt nothing predicts the training mean, so its ``sigma`` is the label's own
spread (its standard deviation); a ``sigma`` well below it means the nuisances carry the label.
Picking the best of a few penalties / ``k`` on the same folds is optimistic by a little; with
hundreds of samples that is far below the effects the audit looks for.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FOLDS = 5
RIDGE_PENALTIES = (0.1, 1.0, 10.0, 100.0, 1000.0)
KNN_NEIGHBOURS = (5, 10, 20)
_KNN_BLOCK = 1024  # test rows per distance block (memory: block x train floats)

Array = NDArray[np.float64]


@dataclass(frozen=True)
class NuisanceFit:
    """Cross-validated fit of one label from the nuisances.

    Attributes:
        n: samples used (finite label).
        spread: standard deviation of the label over those samples.
        ridge_sigma, knn_sigma: held-out error standard deviation of each model (NaN when
            there are too few samples or no varying nuisance).
        ridge_penalty, knn_k: the chosen penalty and neighbour count.
    """

    n: int
    spread: float
    ridge_sigma: float
    knn_sigma: float
    ridge_penalty: float
    knn_k: int

    @property
    def best(self) -> str:
        """``"ridge"`` or ``"knn"``, the one with the smaller sigma (ridge when both NaN)."""
        if np.isnan(self.knn_sigma) or self.ridge_sigma <= self.knn_sigma:
            return "ridge"
        return "knn"

    @property
    def sigma(self) -> float:
        """The sigma of the better model."""
        return self.ridge_sigma if self.best == "ridge" else self.knn_sigma


def fold_ids(n: int, folds: int = FOLDS, seed: int = 0) -> NDArray[np.int64]:
    """(n,) fold number in ``0 .. folds - 1`` of each sample, balanced and shuffled."""
    ids = np.arange(n, dtype=np.int64) % folds
    np.random.default_rng(seed).shuffle(ids)
    return ids


def _standardise(train: Array, test: Array) -> tuple[Array, Array]:
    mean = train.mean(axis=0)
    std = train.std(axis=0)
    std[std == 0] = 1.0
    return (train - mean) / std, (test - mean) / std


def poly2(X: Array) -> Array:
    """(n, f) -> (n, f + f (f + 1) / 2): the columns, then every product ``X_i X_j``, i <= j."""
    i, j = np.triu_indices(X.shape[1])
    return np.concatenate([X, X[:, i] * X[:, j]], axis=1)


def _ridge_predict(X_train: Array, y_train: Array, X_test: Array, penalty: float) -> Array:
    Z_train, Z_test = _standardise(poly2(X_train), poly2(X_test))
    Z_train, Z_test = _standardise(Z_train, Z_test)
    mean = float(y_train.mean())
    gram = Z_train.T @ Z_train + penalty * np.eye(Z_train.shape[1])
    coef = np.linalg.solve(gram, Z_train.T @ (y_train - mean))
    prediction: Array = Z_test @ coef + mean
    return prediction


def _knn_predict(X_train: Array, y_train: Array, X_test: Array, k: int) -> Array:
    Z_train, Z_test = _standardise(X_train, X_test)
    k = min(k, len(Z_train))
    out = np.empty(len(Z_test))
    sq_train = (Z_train**2).sum(axis=1)
    for a in range(0, len(Z_test), _KNN_BLOCK):
        block = Z_test[a : a + _KNN_BLOCK]
        dist = (block**2).sum(axis=1)[:, None] + sq_train[None, :] - 2.0 * block @ Z_train.T
        nearest = np.argpartition(dist, k - 1, axis=1)[:, :k]
        out[a : a + len(block)] = y_train[nearest].mean(axis=1)
    return out


def _cv_sigma(X: Array, y: Array, folds: NDArray[np.int64], model: str, param: float) -> float:
    error = np.empty_like(y)
    for f in np.unique(folds):
        test = folds == f
        if model == "ridge":
            pred = _ridge_predict(X[~test], y[~test], X[test], param)
        else:
            pred = _knn_predict(X[~test], y[~test], X[test], int(param))
        error[test] = pred - y[test]
    return float(np.std(error))


def fit_nuisances(X: Array, y: Array, folds: int = FOLDS) -> NuisanceFit:
    """Cross-validated ridge and k-NN fits of ``y`` from ``X``.

    Args:
        X: (n, f) nuisances (any units; standardised inside); constant columns are ignored.
        y: (n,) label; rows with a non-finite label or nuisance are left out.
        folds: the K of K-fold cross-validation.
    """
    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    ok = np.isfinite(y) & np.all(np.isfinite(X), axis=1)
    X, y = X[ok], y[ok]
    n = int(y.size)
    spread = float(np.std(y)) if n else float("nan")
    X = X[:, X.std(axis=0) > 0] if n else X
    if n < 2 * folds or X.shape[1] == 0:
        return NuisanceFit(n, spread, float("nan"), float("nan"), float("nan"), 0)
    ids = fold_ids(n, folds)
    ridge = {p: _cv_sigma(X, y, ids, "ridge", p) for p in RIDGE_PENALTIES}
    knn = {k: _cv_sigma(X, y, ids, "knn", k) for k in KNN_NEIGHBOURS if k < n - n // folds}
    penalty = min(ridge, key=lambda p: ridge[p])
    k = min(knn, key=lambda q: knn[q]) if knn else 0
    return NuisanceFit(n, spread, ridge[penalty], knn.get(k, float("nan")), penalty, k)
