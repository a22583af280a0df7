"""A small gradient-boosted tree ensemble: the learned ranking of parallelogram candidates.

Beyond the paper. Its beliefs (min / max of geometric beliefs, II.C) and the evidence rules of
:mod:`pipeline.shapes` rank the candidates poorly: on unseen simulated tiles (seeds 29-40)
the rule belief separates candidates that match a true roof or wall (IoU >= 0.5) from those
that do not with a ROC AUC of 0.65, and lowering its acceptance threshold *loses* recall
(false candidates then win the conflicts). A tree ensemble over the same evidence (edge support
per side, interior clutter, the band beyond a facade's top, row texture, size, the rule
beliefs) separates them with an AUC of 0.94 there. :func:`pipeline.shapes.organise` uses its
probability as the belief that the conflict rules compare (``ShapeParams.ranker``).

This module holds only the model: the trees as flat arrays, their evaluation (one compiled walk
per candidate over the trees in complete form, a plain reference beside it) and the exchange
format (``.npz``). The features are computed in :mod:`pipeline.shapes`
(:func:`pipeline.shapes.candidate_features`); the ensemble is trained offline by
``bench/train_ranker.py`` (scikit-learn's ``HistGradientBoostingClassifier``, exported here),
so the service needs no learning library.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

import numba
import numpy as np

__all__ = ["TreeEnsemble", "load_ensemble", "export_ensemble", "default_ensemble_path",
           "default_ensemble"]

_MODELS = Path(__file__).resolve().parent / "models"


@dataclass(frozen=True)
class TreeEnsemble:
    """Binary classifier: ``p = sigmoid(baseline + sum of the trees' leaf values)``.

    Every tree is stored in the same ``(T, K)`` node arrays (``K`` = the largest tree's node
    count; unused nodes are leaves of value 0). Node ``k`` of tree ``t`` is a leaf when
    ``left[t, k] < 0``; otherwise a sample goes to ``left`` when its feature
    ``feature[t, k]`` is ``<= threshold[t, k]`` (NaN goes left when ``nan_left``), else to
    ``right``. Node 0 is the root.

    Attributes
    ----------
    features : tuple of str
        Names of the input columns, in order (checked against the caller's).
    feature, left, right : (T, K) int32
    threshold, value : (T, K) float64
    nan_left : (T, K) bool
    baseline : float
        Raw score (log odds) before the trees.
    depth : int
        Longest root-to-leaf path (number of splits).
    meta : dict
        Provenance (training seeds, label, hyper-parameters), kept with the model.
    """

    features: tuple[str, ...]
    feature: np.ndarray
    threshold: np.ndarray
    left: np.ndarray
    right: np.ndarray
    value: np.ndarray
    nan_left: np.ndarray
    baseline: float
    depth: int
    meta: dict

    def __post_init__(self):
        shape = self.feature.shape
        if len(shape) != 2:
            raise ValueError("node arrays must be (trees, nodes)")
        for name in ("threshold", "left", "right", "value", "nan_left"):
            if getattr(self, name).shape != shape:
                raise ValueError(f"{name} has shape {getattr(self, name).shape}, not {shape}")
        inner = self.left >= 0
        if inner.any():
            f = self.feature[inner]
            if f.min() < 0 or f.max() >= len(self.features):
                raise ValueError("a split uses a feature outside the feature list")
            for a in (self.left[inner], self.right[inner]):
                if a.min() < 0 or a.max() >= shape[1]:
                    raise ValueError("a child index is outside its tree")
        if self.depth < 0:
            raise ValueError("depth must be >= 0")
        if self.depth <= _COMPLETE_MAX_DEPTH:
            self._complete  # builds it, and checks that no path is longer than depth
        elif inner.any():
            # The stored-children walk ends only if every child comes after its parent (as
            # trees are stored in pre-order, scikit-learn's included): no cycle to loop on.
            k = np.broadcast_to(np.arange(shape[1]), shape)[inner]
            if (self.left[inner] <= k).any() or (self.right[inner] <= k).any():
                raise ValueError("a child index is not after its parent (the walk would not "
                                 "end)")

    @cached_property
    def _complete(self):
        """The trees as complete binary trees of ``depth`` levels (``(T, 2^D - 1)`` split
        arrays in heap order, ``(T, 2^D)`` leaf values): a leaf above the last level becomes a
        split that sends every sample left (threshold +inf, NaN left) onto copies of itself.
        Every sample then takes exactly ``depth`` steps, each one index computation with no
        data-dependent branch: ~1.7x faster than following the stored children (the
        unpredictable left/right and leaf tests stall the pipeline). Built level by level over
        all trees at once; raises ValueError when a path is longer than ``depth`` (this also
        refuses a model whose child links form a cycle; deeper models are checked for one in
        ``__post_init__``)."""
        D, T = self.depth, self.n_trees
        node = np.zeros((T, 1), np.int64)
        F = np.zeros((T, (1 << D) - 1), np.int64)
        thr = np.full((T, (1 << D) - 1), np.inf)
        nl = np.ones((T, (1 << D) - 1), np.bool_)
        rows = np.arange(T)[:, None]
        for d in range(D):
            inner = self.left[rows, node] >= 0
            lo, hi = (1 << d) - 1, (1 << (d + 1)) - 1
            F[:, lo:hi] = np.where(inner, self.feature[rows, node], 0)
            thr[:, lo:hi] = np.where(inner, self.threshold[rows, node], np.inf)
            nl[:, lo:hi] = np.where(inner, self.nan_left[rows, node], True)
            l_ = np.where(inner, self.left[rows, node], node)
            r_ = np.where(inner, self.right[rows, node], node)
            node = np.stack([l_, r_], axis=2).reshape(T, -1)  # children 2k+1, 2k+2 in heap order
        if (self.left[rows, node] >= 0).any():
            raise ValueError(f"a tree is deeper than depth {D}")
        return F, thr, nl, self.value[rows, node].astype(np.float64)

    @property
    def n_trees(self) -> int:
        return int(self.feature.shape[0])

    def raw_score(self, X: np.ndarray) -> np.ndarray:
        """Log odds of every row of ``X`` ((n, F), columns as :attr:`features`)."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != len(self.features):
            raise ValueError(f"X must be (n, {len(self.features)}), got {X.shape}")
        if len(X) == 0:
            return np.zeros(0)
        if self.depth <= _COMPLETE_MAX_DEPTH:
            F, thr, nl, val = self._complete
            return _raw_score_complete_nb(np.ascontiguousarray(X), F, thr, nl, val,
                                          float(self.baseline), self.depth)
        return _raw_score_nb(X, self.feature, self.threshold, self.left, self.right,
                             self.value, self.nan_left, float(self.baseline))

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """Probability of the positive class for every row of ``X``."""
        return 1.0 / (1.0 + np.exp(-self.raw_score(X)))


#: Up to this depth the trees are evaluated in their complete form (TreeEnsemble._complete:
#: 2^depth leaves per tree, ~25 KB a tree at 10); deeper ones follow their stored children.
_COMPLETE_MAX_DEPTH = 10


@numba.njit(cache=True, nogil=True)
def _raw_score_complete_nb(X, F, thr, nl, val, baseline, depth):
    # pragma: no cover - compiled; checked against raw_score_reference
    # Per sample, every tree in order (the sums in the reference's order: bit-identical), a
    # fixed number of steps: go right when v > threshold, or v is NaN and NaN goes right.
    n = X.shape[0]
    out = np.empty(n)
    first_leaf = (1 << depth) - 1
    for i in range(n):
        acc = baseline
        x = X[i]
        for t in range(F.shape[0]):
            k = 0
            for _ in range(depth):
                v = x[F[t, k]]
                right = (v > thr[t, k]) | ((v != v) & (not nl[t, k]))
                k = 2 * k + 1 + np.int64(right)
            acc += val[t, k - first_leaf]
        out[i] = acc
    return out


@numba.njit(cache=True, nogil=True)
def _raw_score_nb(X, feature, threshold, left, right, value, nan_left, baseline):
    # pragma: no cover - compiled; checked against raw_score_reference
    # Per sample, the walk of every tree (a sequential descent; on the dense tile's 3,941
    # candidates ~29 ms for 200 trees against ~130 ms for level-by-level numpy gathers).
    n = X.shape[0]
    out = np.empty(n)
    for i in range(n):
        acc = baseline
        for t in range(feature.shape[0]):
            k = 0
            while left[t, k] >= 0:
                v = X[i, feature[t, k]]
                if np.isnan(v):
                    go = nan_left[t, k]
                else:
                    go = v <= threshold[t, k]
                k = left[t, k] if go else right[t, k]
            acc += value[t, k]
        out[i] = acc
    return out


def raw_score_reference(model: TreeEnsemble, X: np.ndarray) -> np.ndarray:
    """Plain per-sample, per-tree walk (the tests' reference for :meth:`raw_score`)."""
    out = np.full(len(X), model.baseline)
    for i, x in enumerate(np.asarray(X, np.float64)):
        for t in range(model.n_trees):
            k = 0
            while model.left[t, k] >= 0:
                v = x[model.feature[t, k]]
                left = model.nan_left[t, k] if np.isnan(v) else v <= model.threshold[t, k]
                k = model.left[t, k] if left else model.right[t, k]
            out[i] += model.value[t, k]
    return out


def export_ensemble(model: TreeEnsemble, path: str | Path) -> None:
    """Write ``model`` as a compressed ``.npz`` (what :func:`load_ensemble` reads)."""
    np.savez_compressed(
        path, features=np.array(model.features), feature=model.feature.astype(np.int32),
        threshold=model.threshold, left=model.left.astype(np.int32),
        right=model.right.astype(np.int32), value=model.value, nan_left=model.nan_left,
        baseline=np.float64(model.baseline), depth=np.int32(model.depth),
        meta=np.array(json.dumps(model.meta, sort_keys=True)))


def load_ensemble(path: str | Path) -> TreeEnsemble:
    """Read a model written by :func:`export_ensemble`.

    Raises
    ------
    ValueError
        If the file lacks an array or its arrays do not form a consistent ensemble.
    """
    with np.load(path, allow_pickle=False) as z:
        try:
            return TreeEnsemble(
                features=tuple(str(s) for s in z["features"]), feature=z["feature"],
                threshold=z["threshold"], left=z["left"], right=z["right"], value=z["value"],
                nan_left=z["nan_left"].astype(bool), baseline=float(z["baseline"]),
                depth=int(z["depth"]), meta=json.loads(str(z["meta"])))
        except KeyError as exc:
            raise ValueError(f"{path}: not a tree ensemble ({exc} missing)") from exc


def default_ensemble_path() -> Path:
    return _MODELS / "shapes_ranker.npz"


@lru_cache(maxsize=1)
def default_ensemble() -> TreeEnsemble:
    """The shipped parallelogram ranker (loaded once per process)."""
    return load_ensemble(default_ensemble_path())
