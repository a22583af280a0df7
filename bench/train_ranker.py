"""Train the parallelogram ranker (pipeline/models/shapes_ranker.npz) on simulated tiles.

    pip install -e '.[train]'       # scikit-learn, for training only (the service needs none)
    .venv/bin/python -m bench.train_ranker --seeds $(seq 1 28) --validate $(seq 29 40)

For every training tile (each seed at each offset, as bench_shapes renders them), organise()
runs up to its conflict rules; every candidate parallelogram there gives one row of
:func:`pipeline.shapes.candidate_features`, labelled 1 when it matches a true roof or wall at
IoU >= 0.5 (the bench's criterion; candidates on faces the truth leaves out, e.g. L-shaped
roofs, are 0). A scikit-learn ``HistGradientBoostingClassifier`` is fitted on them and
exported as flat tree arrays (:mod:`pipeline.ranker`). The validation seeds (never the
bench's held-out ones) report the ROC AUC of the rule belief and of the ranker, and the
bench's recall and precision with the new model at several ``ranker_min``.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np

import pipeline.shapes as shp
from bench.bench_shapes import _load, _value, evaluate, fmt, iou_matrix
from pipeline.ranker import TreeEnsemble, default_ensemble, default_ensemble_path, export_ensemble


class _RuleBelief:
    """Stands in for the model while the rows are collected: the rule belief decides."""

    features = shp.RANKER_FEATURES

    @staticmethod
    def predict_proba(X):
        return X[:, 0]


def collect(scenes, params):
    """Feature rows and the best IoU with a truth quad of every candidate of every scene."""
    rows, labels = [], []
    seen = {}
    orig_feat, orig_rank = shp.candidate_features, shp._ranker

    def spy(V, *a, **k):
        X = orig_feat(V, *a, **k)
        seen["V"], seen["X"] = V.copy(), X
        return X

    shp.candidate_features, shp._ranker = spy, lambda: _RuleBelief
    try:
        for sc in scenes:
            seen.clear()
            shp.organise(sc["lines"], params, image_shape=sc["gray"].shape, edges=sc["edges"])
            if "X" not in seen:
                continue
            M = iou_matrix(seen["V"], sc["quads"], sc["gray"].shape)
            rows.append(seen["X"])
            labels.append(M.max(axis=1) if M.size else np.zeros(len(seen["X"])))
    finally:
        shp.candidate_features, shp._ranker = orig_feat, orig_rank
    return np.concatenate(rows), np.concatenate(labels)


def from_sklearn(model, meta: dict) -> TreeEnsemble:
    """The fitted HistGradientBoostingClassifier as a :class:`TreeEnsemble`."""
    trees = [p[0].nodes for p in model._predictors]
    K = max(len(t) for t in trees)
    T = len(trees)
    feature = np.zeros((T, K), np.int32)
    threshold = np.zeros((T, K))
    left = np.full((T, K), -1, np.int32)
    right = np.full((T, K), -1, np.int32)
    value = np.zeros((T, K))
    nan_left = np.zeros((T, K), bool)
    depth = 0
    for t, nodes in enumerate(trees):
        k = len(nodes)
        leaf = nodes["is_leaf"].astype(bool)
        feature[t, :k] = np.where(leaf, 0, nodes["feature_idx"])
        threshold[t, :k] = nodes["num_threshold"]
        left[t, :k] = np.where(leaf, -1, nodes["left"])
        right[t, :k] = np.where(leaf, -1, nodes["right"])
        value[t, :k] = np.where(leaf, nodes["value"], 0.0)
        nan_left[t, :k] = nodes["missing_go_to_left"].astype(bool)
        depth = max(depth, int(nodes["depth"].max()))
    return TreeEnsemble(shp.RANKER_FEATURES, feature, threshold, left, right, value, nan_left,
                        float(np.ravel(model._baseline_prediction)[0]), depth, meta)


def _auc(y, p) -> float:
    """ROC AUC by ranks (ties shared)."""
    from scipy.stats import rankdata

    y = np.asarray(y, bool)
    npos, nneg = y.sum(), (~y).sum()
    if npos == 0 or nneg == 0:
        return float("nan")
    r = rankdata(p)
    return float((r[y].sum() - npos * (npos + 1) / 2) / (npos * nneg))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(1, 29)))
    ap.add_argument("--validate", type=int, nargs="*", default=list(range(29, 41)))
    ap.add_argument("--offset", nargs="+", default=["3000,0", "4500,1500"])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--trees", type=int, default=200)
    ap.add_argument("--depth", type=int, default=5)
    ap.add_argument("--learning-rate", type=float, default=0.05)
    ap.add_argument("--min-leaf", type=int, default=20)
    ap.add_argument("--out", default=str(default_ensemble_path()))
    ap.add_argument("--thresholds", type=float, nargs="*", default=[0.25, 0.3, 0.35, 0.4, 0.5])
    ap.add_argument("--set", nargs="+", metavar="NAME=V", default=[],
                    help="ShapeParams overrides for collecting and validating (the candidates "
                         "the model is trained on depend on them)")
    args = ap.parse_args(argv)
    try:
        from sklearn.ensemble import HistGradientBoostingClassifier
    except ImportError:
        print("scikit-learn is needed for training: pip install -e '.[train]'", file=sys.stderr)
        return 2
    offsets = [tuple(float(v) for v in o.split(",")) for o in args.offset]
    params = shp.ShapeParams()
    params = replace(params, **{k: _value(params, k, v) for k, v in (a.split("=") for a in args.set)})
    t0 = time.perf_counter()
    X, iou = collect(_load(args.seeds, args.size, offsets), params)
    y = iou >= 0.5
    print(f"train: {len(args.seeds)} seeds x {len(offsets)} offsets, {len(X)} candidates, "
          f"{int(y.sum())} at IoU >= 0.5 ({time.perf_counter() - t0:.0f} s)")
    clf = HistGradientBoostingClassifier(
        max_iter=args.trees, learning_rate=args.learning_rate, max_depth=args.depth,
        min_samples_leaf=args.min_leaf, early_stopping=False, random_state=0)
    clf.fit(X, y)
    meta = {"seeds": args.seeds, "offsets": args.offset, "size": args.size,
            "trees": args.trees, "depth": args.depth, "learning_rate": args.learning_rate,
            "min_samples_leaf": args.min_leaf, "label": "IoU >= 0.5 with a true roof or wall",
            "rows": int(len(X)), "positives": int(y.sum()), "params": args.set}
    model = from_sklearn(clf, meta)
    gap = np.abs(model.predict_proba(X) - clf.predict_proba(X)[:, 1]).max()
    print(f"exported {model.n_trees} trees (depth {model.depth}); max |p - sklearn p| on the "
          f"training rows {gap:.2e}")
    export_ensemble(model, args.out)
    default_ensemble.cache_clear()
    print(f"wrote {args.out}")
    if args.validate:
        val = _load(args.validate, args.size, offsets)
        Xv, iou_v = collect(val, params)
        yv = iou_v >= 0.5
        pv = model.predict_proba(Xv)
        print(f"validate: {len(args.validate)} seeds, {len(Xv)} candidates; ROC AUC rule "
              f"belief {_auc(yv, Xv[:, 0]):.3f}, ranker {_auc(yv, pv):.3f}")
        print(f"  rules        {fmt(evaluate(val, replace(params, ranker=False), 0.5))}")
        orig, shp._ranker = shp._ranker, lambda: model  # the model just trained, wherever written
        try:
            for t in args.thresholds:
                print(f"  ranker > {t:.2f} "
                      f"{fmt(evaluate(val, replace(params, ranker_min=t), 0.5))}")
        finally:
            shp._ranker = orig
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
