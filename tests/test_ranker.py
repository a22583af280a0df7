"""Tests of pipeline.ranker (the tree ensemble) and of the learned ranking in organise()."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from pipeline.ranker import (
    TreeEnsemble,
    default_ensemble,
    export_ensemble,
    load_ensemble,
    raw_score_reference,
)
from pipeline.shapes import RANKER_FEATURES, ShapeParams, organise


def _stump_ensemble() -> TreeEnsemble:
    """Two trees on two features: t0 splits x0 at 0.5 (-1 / +1, NaN right), t1 splits x1 at
    2.0 then x0 at -1.0; baseline 0.25."""
    feature = np.array([[0, 0, 0, 0, 0], [1, 0, 0, 0, 0]], np.int32)
    threshold = np.array([[0.5, 0, 0, 0, 0], [2.0, -1.0, 0, 0, 0]])
    left = np.array([[1, -1, -1, -1, -1], [1, 3, -1, -1, -1]], np.int32)
    right = np.array([[2, -1, -1, -1, -1], [2, 4, -1, -1, -1]], np.int32)
    value = np.array([[0, -1.0, 1.0, 0, 0], [0, 0, 0.5, -0.25, 0.75]])
    nan_left = np.array([[False] * 5, [True] * 5])
    return TreeEnsemble(("a", "b"), feature, threshold, left, right, value, nan_left, 0.25, 2,
                        {"note": "test"})


def test_ensemble_gives_the_known_scores():
    m = _stump_ensemble()
    X = np.array([[0.0, 0.0],      # t0 left -1; t1: x1 <= 2 -> node 1, x0 > -1 -> 0.75
                  [1.0, 3.0],      # t0 right +1; t1 right 0.5
                  [-2.0, 1.0],     # -1; t1 node 1, x0 <= -1 -> -0.25
                  [np.nan, np.nan]])  # t0 NaN right +1; t1 NaN left, NaN left -> -0.25
    want = 0.25 + np.array([-1 + 0.75, 1 + 0.5, -1 - 0.25, 1 - 0.25])
    np.testing.assert_allclose(m.raw_score(X), want)
    np.testing.assert_allclose(m.predict_proba(X), 1 / (1 + np.exp(-want)))
    np.testing.assert_allclose(raw_score_reference(m, X), want)


def test_shipped_ranker_matches_the_plain_tree_walk():
    m = default_ensemble()
    assert m.features == RANKER_FEATURES
    assert m.n_trees >= 50 and m.depth >= 2
    assert m.meta["label"].startswith("IoU >= 0.5")
    rng = np.random.default_rng(7)
    X = rng.normal(0.5, 1.0, (300, len(RANKER_FEATURES))) * rng.choice([1, 10, 100], (1, len(RANKER_FEATURES)))
    X[rng.random(X.shape) < 0.05] = np.nan
    # values exactly at split thresholds go left
    inner = m.left >= 0
    X[:20, m.feature[inner][:20]] = m.threshold[inner][:20]
    # the same sums in the same order: bit-identical
    np.testing.assert_array_equal(m.raw_score(X), raw_score_reference(m, X))
    p = m.predict_proba(X)
    assert ((p > 0) & (p < 1)).all()


def test_export_and_load_round_trip(tmp_path):
    m = _stump_ensemble()
    export_ensemble(m, tmp_path / "m.npz")
    back = load_ensemble(tmp_path / "m.npz")
    assert back.features == m.features and back.depth == 2 and back.meta == {"note": "test"}
    X = np.array([[0.0, 0.0], [1.0, 3.0]])
    np.testing.assert_array_equal(back.raw_score(X), m.raw_score(X))


def test_malformed_ensembles_are_refused(tmp_path):
    m = _stump_ensemble()
    with pytest.raises(ValueError, match="shape"):
        replace(m, value=m.value[:, :3])
    with pytest.raises(ValueError, match="feature"):
        replace(m, feature=np.where(m.left >= 0, 5, 0).astype(np.int32))
    with pytest.raises(ValueError, match="child"):
        replace(m, left=np.where(m.left >= 0, 9, -1).astype(np.int32))
    np.savez(tmp_path / "bad.npz", features=np.array(["a"]))
    with pytest.raises(ValueError, match="not a tree ensemble"):
        load_ensemble(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match=r"X must be \(n, 2\)"):
        m.raw_score(np.zeros((3, 5)))
    # a path longer than the declared depth, and child links that form a cycle
    with pytest.raises(ValueError, match="deeper than depth 1"):
        replace(m, depth=1)
    with pytest.raises(ValueError, match="deeper than depth"):
        replace(m, left=np.where(m.left >= 0, 0, -1).astype(np.int32))


def _chain_ensemble(depth: int) -> TreeEnsemble:
    """One tree splitting x0 at 0, 1, ..., depth - 1 down its right spine (leaf j: value j),
    NaN going right at even levels."""
    k = 2 * depth + 1
    feature = np.zeros((1, k), np.int32)
    threshold = np.zeros((1, k))
    left = np.full((1, k), -1, np.int32)
    right = np.full((1, k), -1, np.int32)
    value = np.zeros((1, k))
    nan_left = np.zeros((1, k), bool)
    for d in range(depth):  # inner node 2d: left leaf 2d+1 (value d), right node 2d+2
        threshold[0, 2 * d] = d
        left[0, 2 * d], right[0, 2 * d] = 2 * d + 1, 2 * d + 2
        value[0, 2 * d + 1] = d
        nan_left[0, 2 * d] = d % 2 == 1
    value[0, 2 * depth] = depth
    return TreeEnsemble(("x",), feature, threshold, left, right, value, nan_left, 0.0, depth, {})


@pytest.mark.parametrize("depth", [3, 14])  # complete form, and the stored-children walk
def test_deep_and_unbalanced_trees_give_the_plain_walk(depth):
    m = _chain_ensemble(depth)
    X = np.array([[-5.0], [0.0], [0.5], [2.0], [2.5], [100.0], [np.nan]])
    want = np.array([0, 0, 1, 2, 3, depth, 1.0 if depth > 1 else depth])
    np.testing.assert_array_equal(raw_score_reference(m, X), want)
    np.testing.assert_array_equal(m.raw_score(X), want)


def test_a_deep_model_with_a_cycle_is_refused():
    # beyond the complete form's depth the children are checked instead: a link back to the
    # root would make the walk loop forever
    m = _chain_ensemble(14)
    left = m.left.copy()
    left[0, 4] = 0
    with pytest.raises(ValueError, match="not after its parent"):
        replace(m, left=left)


@pytest.fixture(scope="module")
def unseen_tiles():
    """Two simulated tiles the ranker was not trained on (it saw seeds 1-28 and 41-80)."""
    from bench.bench_shapes import _load

    return _load([81, 82], 1024, [(3000.0, 0.0)])


def _counts(scenes, params):
    from bench.bench_shapes import match

    found = det = ok = truth = 0
    for sc in scenes:
        P = organise(sc["lines"], params, image_shape=sc["gray"].shape,
                     edges=sc["edges"]).parallelograms
        dm, tm = match(P.vertices, sc["quads"], 0.5, sc["gray"].shape)
        found += int(tm.sum())
        truth += len(tm)
        ok += int(dm.sum())
        det += len(dm)
    return found / truth, ok / max(det, 1)


def test_ranker_finds_more_true_faces_than_the_rules_on_unseen_tiles(unseen_tiles):
    # Measured with the shipped model: rules 59 of 81 true roofs and walls (precision 0.57),
    # ranker 67 of 81 (0.62).
    r_rules, p_rules = _counts(unseen_tiles, ShapeParams(ranker=False))
    r_rank, p_rank = _counts(unseen_tiles, ShapeParams())
    assert r_rank >= r_rules + 0.05
    assert p_rank >= 0.55 and p_rank >= p_rules - 0.05


def test_ranker_threshold_and_beliefs(unseen_tiles):
    sc = unseen_tiles[0]
    kw = dict(image_shape=sc["gray"].shape, edges=sc["edges"])
    P = organise(sc["lines"], ShapeParams(), **kw).parallelograms
    assert len(P) > 10 and (P.belief > 0.25).all() and (P.belief <= 1).all()
    # nothing is believed more than 1: a threshold of 1 leaves no parallelogram
    assert len(organise(sc["lines"], ShapeParams(ranker_min=1.0), **kw).parallelograms) == 0
    strict = organise(sc["lines"], ShapeParams(ranker_min=0.6), **kw).parallelograms
    assert 0 < len(strict) < len(P) and (strict.belief > 0.6).all()
    # without the image evidence there is no ranking: the paper's grouping alone
    a = organise(sc["lines"], ShapeParams(), image_shape=sc["gray"].shape).parallelograms
    b = organise(sc["lines"], ShapeParams(ranker=False), image_shape=sc["gray"].shape).parallelograms
    np.testing.assert_array_equal(a.vertices, b.vertices)


def test_export_from_scikit_learn_gives_its_probabilities():
    sklearn = pytest.importorskip("sklearn.ensemble")
    from bench.train_ranker import from_sklearn

    rng = np.random.default_rng(3)
    X = rng.normal(size=(600, len(RANKER_FEATURES)))
    y = (X[:, 0] + 0.5 * X[:, 3] * X[:, 5] + rng.normal(0, 0.3, 600)) > 0
    X[rng.random(X.shape) < 0.05] = np.nan  # missing values take the trained side
    clf = sklearn.HistGradientBoostingClassifier(max_iter=30, max_depth=4, random_state=0,
                                                 early_stopping=False).fit(X, y)
    m = from_sklearn(clf, {"note": "test"})
    Xt = rng.normal(size=(200, len(RANKER_FEATURES)))
    Xt[rng.random(Xt.shape) < 0.05] = np.nan
    np.testing.assert_allclose(m.predict_proba(Xt), clf.predict_proba(Xt)[:, 1], atol=1e-12)
    assert m.n_trees == 30 and m.depth <= 4


def test_service_warm_up_loads_the_ranker():
    # The warm-up tile has no vanishing point, so it loads the ranker explicitly: the first
    # off-nadir tile a client posts does not pay for reading the model and its kernel.
    from service import warmup

    default_ensemble.cache_clear()
    warmup.warm_up()
    assert default_ensemble.cache_info().currsize == 1


def test_training_rows_are_the_candidates_the_ranker_sees(unseen_tiles):
    # bench/train_ranker.collect: one row per candidate at the conflict stage, labelled with
    # its best IoU; the stand-in model it runs with makes the rules decide meanwhile.
    import pipeline.shapes as shp
    from bench.train_ranker import collect

    X, iou = collect(unseen_tiles[:1], ShapeParams())
    assert X.shape[1] == len(RANKER_FEATURES) and len(X) == len(iou) > 50
    assert np.isfinite(X).all() and ((iou >= 0) & (iou <= 1)).all()
    assert 0.1 < (iou >= 0.5).mean() < 0.9
    # ... and puts the module's functions back
    assert shp._ranker.__name__ == "_ranker"
    assert shp.candidate_features.__name__ == "candidate_features"
