import numpy as np
import pytest

from uaq_monitor.runtime.metrics import OODMetrics, detection_metrics, fpr_at_tpr


def test_perfect_separation_higher_is_in_distribution():
    m = detection_metrics(id_scores=[5.0, 6.0, 7.0], ood_scores=[-1.0, 0.0, 1.0])
    assert m.fpr95 == 0.0
    assert m.auroc == 1.0
    assert m.aupr_in == 1.0
    assert m.aupr_out == 1.0


def test_reversed_scores_are_worst_case():
    m = detection_metrics(id_scores=[-1.0, 0.0], ood_scores=[5.0, 6.0])
    assert m.fpr95 == 1.0
    assert m.auroc == 0.0


def test_fpr95_by_hand():
    # 20 ID scores 1..20: accepting 95% of them (19) needs the threshold at 2.
    # OOD scores: 0.5 (rejected), 1.5 (rejected), 2.5, 3.5 (accepted) -> FPR = 2 / 4.
    id_s = np.arange(1, 21, dtype=float)
    ood_s = np.array([0.5, 1.5, 2.5, 3.5])
    assert fpr_at_tpr(id_s, ood_s, 0.95) == pytest.approx(0.5)
    # At 100% TPR the threshold is 1: three of four OOD scores are accepted.
    assert fpr_at_tpr(id_s, ood_s, 1.0) == pytest.approx(0.75)


def test_auroc_matches_pairwise_definition():
    rng = np.random.default_rng(0)
    id_s, ood_s = rng.normal(1.0, 1.0, 300), rng.normal(0.0, 1.0, 200)
    pairwise = np.mean(id_s[:, None] > ood_s[None, :])
    assert detection_metrics(id_s, ood_s).auroc == pytest.approx(pairwise, abs=1e-12)


@pytest.mark.parametrize("bad", [[], [np.nan, 1.0], [np.inf]])
def test_invalid_scores_are_rejected(bad):
    with pytest.raises(ValueError):
        detection_metrics(bad, [0.0, 1.0])


def test_streaming_object_equals_function():
    rng = np.random.default_rng(1)
    id_s, ood_s = rng.normal(2, 1, 100), rng.normal(0, 1, 80)
    acc = OODMetrics()
    acc.update(id_s[:50], True)
    acc.update(np.concatenate([id_s[50:], ood_s]), np.r_[np.ones(50, bool), np.zeros(80, bool)])
    assert acc.compute() == detection_metrics(id_s, ood_s)
    acc.reset()
    with pytest.raises(ValueError):
        acc.compute()
