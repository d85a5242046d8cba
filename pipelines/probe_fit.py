"""The probes of ``craft probe`` (``pipelines.probe``): folds of whole task variations, the
logistic and ridge fits, and their cross-validated scores.

Every context is scored by the probe fitted on the folds that do not hold its variation;
features are standardised with the fit side's statistics (the other side clipped to its range),
and each metric is computed once on the pooled out-of-fold predictions. The ridge penalty is
chosen per fit by a cross-validation inside the fit side (``RIDGE_L2``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from craft_model.modeling_belief import MIN_STD

L2 = 1e-3  # per-sample weight penalty of the logistic probe (features are standardised)
# the ridge probe's penalties, one chosen per fit by cross-validation inside the fit side: a
# fixed small one overfits ~40 state features on a hundred contexts, and a feature that is
# nearly constant where it is fitted (an untouched object) would carry any weight it gets
RIDGE_L2 = (1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0)


def grouped_folds(groups: np.ndarray, labels: np.ndarray, folds: int, seed: int) -> np.ndarray:
    """Fold id (C,) of each context: whole groups (task variations) per fold, deterministic.

    Groups are shuffled within each label (task) and dealt round-robin over the folds, so a
    label's groups spread over all folds. At most one fold per group.
    """
    unique, first = np.unique(groups, return_index=True)
    if len(unique) < 2:
        raise ValueError(f"probing holds out task variations, so it needs at least 2; these "
                         f"contexts have {len(unique)}")
    if folds < 2:
        raise ValueError(f"folds must be >= 2, got {folds}")
    n_folds = min(folds, len(unique))
    shuffle = np.random.default_rng(seed).permutation(len(unique))
    order = np.lexsort((shuffle, labels[first]))  # by label, then at random
    group_fold = np.empty(len(unique), np.int64)
    group_fold[order] = np.arange(len(unique)) % n_folds
    return group_fold[np.searchsorted(unique, groups)]


def _standardise(fit: np.ndarray, *others: np.ndarray) -> list[np.ndarray]:
    """Scale by the fit side's statistics; a constant feature is only centred. The other sides
    are clipped to the fit side's range: a feature all but constant where the probe is fitted
    (an object no fitted context touched) must not extrapolate its weight to values never
    fitted, which would score a probe by one outlier."""
    mean, std = fit.mean(0), fit.std(0)
    std = np.where(std < MIN_STD, 1.0, std)
    scaled = (fit - mean) / std
    low, high = (scaled.min(0), scaled.max(0)) if len(fit) else (0.0, 0.0)
    return [scaled, *(np.clip((x - mean) / std, low, high) for x in others)]


def fit_logistic(x: np.ndarray, labels: np.ndarray, n_classes: int, l2: float = L2,
                 max_iter: int = 200) -> np.ndarray:
    """Multinomial logistic regression by LBFGS: weights (D + 1, K), the last row the bias.

    Minimises mean cross-entropy + l2 / 2 * |W|^2 (bias not penalised), which keeps separable
    classes from diverging.
    """
    X = torch.as_tensor(np.c_[x, np.ones(len(x))], dtype=torch.float64)
    y = torch.as_tensor(labels, dtype=torch.long)
    W = torch.zeros(X.shape[1], n_classes, dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.LBFGS([W], lr=1.0, max_iter=max_iter, tolerance_grad=1e-9,
                                  tolerance_change=1e-12, line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        optimizer.zero_grad()
        loss = F.cross_entropy(X @ W, y) + 0.5 * l2 * W[:-1].pow(2).sum()
        loss.backward()
        return loss

    with torch.enable_grad():  # callers may hold no_grad
        optimizer.step(closure)
    return W.detach().numpy()


def fit_ridge(x: np.ndarray, y: np.ndarray, l2: float = L2) -> np.ndarray:
    """Ridge regression in closed form: weights (D + 1, K), the last row the bias.

    Minimises mean squared error + l2 * |W|^2 on centred data (bias not penalised).
    """
    x_mean, y_mean = x.mean(0), y.mean(0)
    xc = x - x_mean
    gram = xc.T @ xc / len(x) + l2 * np.eye(x.shape[1])
    W = np.linalg.solve(gram, xc.T @ (y - y_mean) / len(x))
    return np.vstack([W, y_mean - x_mean @ W])


def fit_ridge_cv(x: np.ndarray, y: np.ndarray, fold: np.ndarray,
                 l2s: Sequence[float] = RIDGE_L2) -> np.ndarray:
    """``fit_ridge`` with the penalty of ``l2s`` that predicts best across ``fold``'s folds of
    these rows (each fold predicted by the fit on the others); the smallest penalty with one
    fold."""
    folds = np.unique(fold)
    if len(folds) < 2:
        return fit_ridge(x, y, l2s[0])
    errors = np.zeros(len(l2s))
    for k in folds:
        test, train = fold == k, fold != k
        for i, l2 in enumerate(l2s):
            errors[i] += ((_with_bias(x[test]) @ fit_ridge(x[train], y[train], l2)
                           - y[test]) ** 2).sum()
    return fit_ridge(x, y, l2s[int(np.argmin(errors))])


def _with_bias(x: np.ndarray) -> np.ndarray:
    return np.c_[x, np.ones(len(x))]


def r2_score(y: np.ndarray, pred: np.ndarray) -> float | None:
    """1 - SSE / SST per column, averaged over the columns that vary; None if none does."""
    if len(y) < 2:
        return None
    y, pred = y.reshape(len(y), -1), pred.reshape(len(pred), -1)
    sst = ((y - y.mean(0)) ** 2).sum(0)
    varies = sst > len(y) * MIN_STD**2
    if not varies.any():
        return None
    sse = ((y - pred) ** 2).sum(0)
    return float(np.mean(1.0 - sse[varies] / sst[varies]))


def out_of_fold(x: np.ndarray, fold: np.ndarray, fit, predict) -> tuple[np.ndarray, np.ndarray]:
    """Predictions of each context by the probe fitted on the other folds.

    ``fit(x_fit, fit_index)`` returns a model, ``predict(model, x)`` its predictions. Returns
    (scored mask, predictions of the scored rows); a fold with nothing to fit on is unscored.
    """
    scored = np.zeros(len(x), bool)
    preds = []
    for k in np.unique(fold):
        test, train = fold == k, fold != k
        if not train.any():
            continue
        x_fit, x_test = _standardise(x[train], x[test])
        preds.append((np.flatnonzero(test), predict(fit(x_fit, train), x_test)))
        scored |= test
    order = np.concatenate([i for i, _ in preds]) if preds else np.zeros(0, np.int64)
    values = np.concatenate([p for _, p in preds]) if preds else np.zeros(0)
    return scored, values[np.argsort(order)]


def cross_val_accuracy(x: np.ndarray, labels: np.ndarray, fold: np.ndarray,
                       n_classes: int) -> float | None:
    """Out-of-fold accuracy of the logistic probe; None if no fold could be scored."""
    scored, pred = out_of_fold(
        x, fold, lambda xf, train: fit_logistic(xf, labels[train], n_classes),
        lambda W, xt: (_with_bias(xt) @ W).argmax(1))
    return float((pred == labels[scored]).mean()) if scored.any() else None


def cross_val_r2(x: np.ndarray, y: np.ndarray, fold: np.ndarray) -> float | None:
    """R^2 (``r2_score``) of the pooled out-of-fold ridge predictions; None where some fit side
    holds a single target value (one variation: a probe fitted there can only predict it)."""
    y2 = y.reshape(len(y), -1)
    for k in np.unique(fold):
        fit = y2[fold != k]
        if len(fit) and not (fit.std(0) > MIN_STD).any():
            return None
    scored, pred = out_of_fold(x, fold,
                               lambda xf, train: fit_ridge_cv(xf, y[train], fold[train]),
                               lambda W, xt: _with_bias(xt) @ W)
    return r2_score(y[scored], pred) if scored.any() else None
