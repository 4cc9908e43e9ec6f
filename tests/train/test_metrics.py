"""The paper's metrics on hand-computed arrays (REFERENCE section 2, docs/metrics.md)."""

import numpy as np
import pytest

from thinkjepa_train.tasks.metrics import contact_metrics, latent_metrics, roc_auc, roc_curve, trajectory_metrics

pytestmark = pytest.mark.unit


def test_trajectory_metrics_by_hand():
    gt = np.zeros((2, 2, 2, 3))
    pred = np.zeros((2, 2, 2, 3))
    pred[0, 0, 0] = [0.03, 0.04, 0.0]  # err 0.05: not < 0.05
    pred[0, 1, 1] = [0.0, 0.0, 0.02]  # err 0.02
    pred[1, 1, 0] = [0.1, 0.0, 0.0]  # err 0.1
    # sample 0 errors [[.05, 0], [0, .02]] -> ADE .0175, FDE (0 + .02)/2 = .01
    # sample 1 errors [[0, 0], [.1, 0]]   -> ADE .025,  FDE (.1 + 0)/2 = .05
    m = trajectory_metrics(pred, gt)
    assert m["ade"] == pytest.approx((0.0175 + 0.025) / 2)
    assert m["fde"] == pytest.approx((0.01 + 0.05) / 2)
    assert m["acc"] == pytest.approx(6 / 8)  # .05 and .1 fail, six entries pass


def test_trajectory_metrics_mask_leaves_out_invalid_joints():
    gt = np.zeros((1, 2, 2, 3))
    pred = np.zeros((1, 2, 2, 3))
    pred[0, :, 1] = [1.0, 0.0, 0.0]  # joint 1 is wrong everywhere but masked
    valid = np.array([[[True, False], [True, False]]])
    assert trajectory_metrics(pred, gt, valid) == {"ade": 0.0, "fde": 0.0, "acc": 1.0}
    assert trajectory_metrics(pred, gt)["ade"] == pytest.approx(0.5)


def test_latent_metrics_by_hand():
    target = np.array([[[1.0, 0.0], [0.0, 2.0]]])  # two tokens, D = 2
    pred = np.array([[[1.0, 0.0], [0.0, -2.0]]])
    m = latent_metrics(pred, target)
    assert m["fd"] == pytest.approx((0 + 4) / 2)
    # element errors 0, 0, 0, 4 -> smooth L1: 0, 0, 0, 4 - 0.5
    assert m["sl1"] == pytest.approx(3.5 / 4)
    assert m["cd"] == pytest.approx((0 + 2) / 2)  # cosine 1 and -1
    small = latent_metrics(np.array([[0.5, 0.0]]), np.array([[0.0, 0.0]]))
    assert small["sl1"] == pytest.approx(0.5 * 0.25 / 2)  # quadratic branch under beta = 1


def test_contact_metrics_by_hand():
    labels = np.array([1, 1, 0, 0, 0])
    probs = np.array([0.9, 0.4, 0.6, 0.2, 0.1])
    m = contact_metrics(labels, probs)
    assert m["acc"] == pytest.approx(3 / 5)
    assert m["balanced_acc"] == pytest.approx((1 / 2 + 2 / 3) / 2)
    # pairs (pos, neg): 0.9 beats all 3, 0.4 beats 0.2 and 0.1 -> 5 of 6
    assert m["auc"] == pytest.approx(5 / 6)


def test_auc_counts_ties_half_and_one_class_is_nan():
    assert roc_auc(np.array([1, 0]), np.array([0.5, 0.5])) == pytest.approx(0.5)
    assert roc_auc(np.array([1, 1, 0]), np.array([0.7, 0.3, 0.3])) == pytest.approx((1 + 0.5) / 2)
    assert np.isnan(roc_auc(np.array([1, 1]), np.array([0.2, 0.3])))


def test_roc_curve_area_matches_auc():
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 2, 50)
    scores = rng.random(50) + 0.3 * labels
    fpr, tpr = roc_curve(labels, scores)
    assert fpr[0] == 0 and tpr[0] == 0 and fpr[-1] == 1 and tpr[-1] == 1
    area = float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2))  # the trapezoid rule (np.trapezoid needs numpy 2)
    assert area == pytest.approx(roc_auc(labels, scores))


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError):
        trajectory_metrics(np.zeros((1, 2, 3, 3)), np.zeros((1, 2, 4, 3)))
    with pytest.raises(ValueError):
        latent_metrics(np.zeros((2, 3)), np.zeros((3, 3)))
