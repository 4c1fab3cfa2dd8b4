import json

import numpy as np
import pytest

from uaq_monitor import Guard
from uaq_monitor.artifact import bundled_dir, bundled_models, load_artifact
from uaq_monitor.runtime.calibration import FORMAT_VERSION, Calibration

EXPECTED = {"cartpole-energy-dqn", "cartpole-dqn", "chain-energy-dqn", "pong-energy-dqn"}


def test_bundled_models_ship_with_card_and_paired_calibration():
    names = set(bundled_models())
    assert names >= EXPECTED
    for name in names:
        d = bundled_dir() / name
        art = load_artifact(name)
        cal = Calibration.load(d / "calibration.json")
        cal.check_model(art.sha256, name)
        assert (d / "card.md").read_text().count(art.sha256) == 1  # the card names this file
        assert cal.tpr_target == 0.95 and cal.confidence == 0.95
        # made by today's rule from rolled-out episodes (scripts/build_models.py refreshes
        # them): the threshold a user gets holds on fresh episodes, not only on fresh states
        raw = json.loads((d / "calibration.json").read_text())
        assert raw["format_version"] == FORMAT_VERSION and cal.method == "episode", name


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_guard_loads_a_bundled_model_by_name(name):
    g = Guard.load(name, fallback_action=0)  # its calibration comes with it
    assert g.calibration is not None and g.threshold == g.calibration.threshold
    shape = g.artifact.obs_shape
    assert g.decide(np.zeros(shape, np.float32)).reason in ("in_distribution", "below_threshold")


def test_far_states_fool_vanilla_dqn_but_not_ours():
    # The paper's point: without the regulariser the energy extrapolates upwards off the data.
    far = np.full(4, 1e3, np.float32)
    ours = Guard.load("cartpole-energy-dqn", on_ood="abstain").decide(far)
    vanilla = Guard.load("cartpole-dqn", on_ood="abstain").decide(far)
    assert not ours.in_distribution and ours.energy < 0
    assert vanilla.energy > vanilla.threshold  # the score is fooled ...
    assert not vanilla.in_distribution and vanilla.reason == "out_of_bounds"  # the guard not


def test_chain_model_separates_the_paper_states():
    g = Guard.load("chain-energy-dqn", on_ood="abstain")
    inside = g.decide_batch(np.arange(1, 6, dtype=np.float32).reshape(-1, 1))
    outside = g.decide_batch(np.r_[np.arange(-10, 0), np.arange(7, 17)].reshape(-1, 1))
    assert inside.in_distribution.all() and not outside.in_distribution.any()
    meta = json.loads(json.dumps(g.artifact.metadata))
    assert meta["env_id"] == "uaq/Chain-v0" and meta["reg_weight"] == 0.01
