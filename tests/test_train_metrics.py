"""AUC, AP, ECE and temperature scaling against hand-computed answers."""

import numpy as np
import pytest

from train.evaluate import cross_fitted_calibration
from train.metrics import (average_precision, ece_noise_floor, expected_calibration_error,
                           fit_temperature, margins, probabilities, reliability, roc_auc,
                           summarise, within_group_auc)


def test_auc_and_ap_by_hand():
    labels = np.array([0, 0, 1, 1])
    scores = np.array([0.1, 0.4, 0.35, 0.8])
    # positive/negative pairs ranked right: (0.35 > 0.1), (0.8 > 0.1), (0.8 > 0.4): 3 of 4
    assert roc_auc(labels, scores) == pytest.approx(0.75)
    # ranked 0.8(+) 0.4(-) 0.35(+) 0.1(-): precision 1 at recall 1/2, 2/3 at recall 1
    assert average_precision(labels, scores) == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)


def test_auc_and_ap_with_ties():
    labels = np.array([1, 0, 1, 0, 0])
    assert roc_auc(labels, np.full(5, 0.3)) == pytest.approx(0.5)
    assert average_precision(labels, np.full(5, 0.3)) == pytest.approx(0.4)
    # a tie between one positive and one negative counts a half: (1 + 1 + 0.5 + 1 + 1 + 1) / 6
    scores = np.array([0.9, 0.5, 0.5, 0.1, 0.2])
    assert roc_auc(labels, scores) == pytest.approx(5.5 / 6)
    # thresholds 0.9 (tp 1, fp 0) then 0.5 (tp 2, fp 1): 0.5 * 1 + 0.5 * 2/3
    assert average_precision(labels, scores) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert np.isnan(roc_auc(np.zeros(3), np.ones(3)))


def test_ece_of_a_calibrated_predictor_is_zero_and_of_a_shifted_one_the_shift():
    rng = np.random.default_rng(0)
    p = rng.uniform(0.1, 0.8, 400_000)
    labels = rng.random(p.shape) < p
    assert expected_calibration_error(labels, p) < 0.005
    assert expected_calibration_error(labels, p + 0.1) == pytest.approx(0.1, abs=0.005)
    table = reliability(labels, p + 0.1)
    assert len(table["count"]) == 15 and table["count"].sum() == len(p)


def test_temperature_recovers_the_overconfidence_factor():
    rng = np.random.default_rng(1)
    margin = rng.normal(0, 2, 100_000)
    labels = (rng.random(margin.shape) < 1 / (1 + np.exp(-margin))).astype(int)
    logits = np.stack([np.zeros_like(margin), 3.0 * margin], 1)  # 3x overconfident
    assert fit_temperature(labels, logits) == pytest.approx(3.0, rel=0.03)


def test_summary_confusion_counts():
    labels = np.array([1, 1, 0, 0, 0])
    probs = np.array([0.9, 0.2, 0.7, 0.1, 0.4])
    s = summarise(labels, probs)
    assert (s["tp"], s["fn"], s["fp"], s["tn"]) == (1, 1, 1, 2)
    assert s["accuracy"] == pytest.approx(0.6) and s["predicted_positive_rate"] == pytest.approx(0.4)


def test_confident_predictions_are_ranked_by_margin_not_rounded_probability():
    labels = np.array([1, 0, 1, 0])
    logits = np.array([[0.0, 50.0], [0.0, 45.0], [0.0, 60.0], [0.0, -3.0]])
    probs = probabilities(logits)
    assert (probs[:3] == 1.0).all()  # float64 rounds: as probabilities, three rows tie
    assert roc_auc(labels, probs) == pytest.approx(0.75)  # the two ties count a half each
    s = summarise(labels, probs, margins(logits))
    assert s["auc"] == 1.0 and s["ap"] == 1.0 and s["accuracy"] == 0.75
    np.testing.assert_allclose(probabilities(np.array([[0.0, 0.0], [1.0, -1.0]]), 2.0),
                               [0.5, 1 / (1 + np.e)])


def test_cross_fitted_temperature_is_scored_on_rows_it_was_not_fitted_on():
    rng = np.random.default_rng(2)
    margin = rng.normal(0, 2, 20_000)
    labels = (rng.random(margin.shape) < 1 / (1 + np.exp(-margin))).astype(int)
    logits = np.stack([np.zeros_like(margin), 3.0 * margin], 1)  # 3x overconfident
    held_out = cross_fitted_calibration(labels, logits)
    assert held_out["temperatures"] == pytest.approx([3.0, 3.0], rel=0.08)
    raw_ece = expected_calibration_error(labels, probabilities(logits))
    assert held_out["ece"] < 0.3 * raw_ece


def test_no_temperature_lowers_the_ece_below_calibration_in_the_large():
    # the test side's positive rate is shifted from the one the network learnt: |mean P - rate|
    # bounds the ECE from below, before and after any temperature
    rng = np.random.default_rng(4)
    margin = rng.normal(0, 2, 50_000)
    labels = (rng.random(margin.shape) < 1 / (1 + np.exp(-(margin - 1.0)))).astype(int)
    logits = np.stack([np.zeros_like(margin), margin], 1)
    for temperature in (0.5, 1.0, 2.0, fit_temperature(labels, logits)):
        s = summarise(labels, probabilities(logits, temperature))
        bias = abs(s["mean_probability"] - s["positive_rate"])
        assert bias > 0.1 and s["ece"] >= bias - 1e-12


def test_the_ece_noise_floor_is_the_ece_of_a_calibrated_predictor():
    rng = np.random.default_rng(5)
    probs = rng.beta(0.8, 1.2, 2000)
    draws = [reliability((rng.random(probs.shape) < probs).astype(int), probs) for _ in range(300)]
    simulated = np.mean([d["ece"] for d in draws])
    assert ece_noise_floor(draws[0]) == pytest.approx(simulated, rel=0.1)
    assert ece_noise_floor(draws[0]) == pytest.approx(0.03, abs=0.01)  # about 0.03 at 2,000 rows


def test_the_within_image_auc_ranks_each_images_rows_alone():
    # image 1 ranked perfectly, image 2 backwards, image 3 holds one class only: mean (1 + 0) / 2,
    # though the pooled AUC over all rows is higher than either image's order alone says
    labels = np.array([1, 0, 0, 1, 0, 1, 1])
    scores = np.array([0.9, 0.8, 0.7, 0.1, 0.2, 0.5, 0.6])
    images = np.array([1, 1, 1, 2, 2, 3, 3])
    got = within_group_auc(labels, scores, images)
    assert got == {"auc_within_image": 0.5, "images_ranked": 2}
    assert np.isnan(within_group_auc(labels[:1], scores[:1], images[:1])["auc_within_image"])
