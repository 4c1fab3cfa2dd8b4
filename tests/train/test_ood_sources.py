import numpy as np
import pytest

from uaq_monitor.errors import ConfigError
from uaq_monitor.train.ood import (
    ChainStates,
    GaussianStates,
    NoiseSquareStates,
    box_default,
    make_ood_source,
)

CP_LOW = np.array([-4.8, -np.inf, -0.418, -np.inf])


def test_cartpole_gaussian_is_clamped_to_bounds():
    src = GaussianStates((2.0, 5.0, 0.2, 5.0), CP_LOW, -CP_LOW)
    x = src(np.zeros((20000, 4), np.float32), np.random.default_rng(0))
    assert x.shape == (20000, 4) and x.dtype == np.float32
    assert x[:, 0].min() >= -4.8 and x[:, 0].max() <= 4.8
    assert x[:, 2].min() >= -0.418 and x[:, 2].max() <= 0.418
    assert np.abs(x[:, 0]).max() == pytest.approx(4.8)  # some draws are clamped
    assert np.std(x[:, 1]) == pytest.approx(5.0, rel=0.05)  # unbounded: plain Gaussian


def test_box_default_std():
    src = box_default(CP_LOW, -CP_LOW)
    assert np.allclose(src.std, [4.8, 5.0, 0.418, 5.0])
    with pytest.raises(ConfigError):
        GaussianStates((1.0, 2.0), CP_LOW, -CP_LOW)  # wrong length


def test_chain_states_lie_off_the_chain():
    x = ChainStates()(np.zeros((5000, 1), np.float32), np.random.default_rng(0))
    assert np.all((x <= -1.0) | (x >= 7.0))
    assert x.min() >= -20.0 and x.max() <= 26.0
    assert np.mean(x < 0) == pytest.approx(0.5, abs=0.05)


def test_noise_square_replaces_one_square_per_frame():
    rng = np.random.default_rng(0)
    frames = np.full((64, 2, 40, 40), 7, np.uint8)
    out = NoiseSquareStates(alpha=0.25)(frames, rng)
    assert out.dtype == np.uint8 and out.shape == frames.shape
    assert np.all(frames == 7)  # input untouched
    for f in out:
        changed = np.argwhere((f != 7).any(axis=0))
        ys, xs = changed[:, 0], changed[:, 1]
        h, w = ys.max() - ys.min() + 1, xs.max() - xs.min() + 1
        # the noise region is one square of side >= alpha * W (a few noise pixels may equal 7)
        assert h == pytest.approx(w, abs=2) and max(h, w) >= 10
    with pytest.raises(ValueError):
        NoiseSquareStates()(np.zeros((2, 40, 40), np.uint8), rng)


@pytest.mark.parametrize(
    "location, corner",
    [("upper-left", (0, 0)), ("upper-right", (0, 1)), ("lower-left", (1, 0)),
     ("lower-right", (1, 1)), ("middle", None)],
)  # fmt: skip
def test_noise_square_at_a_fixed_location(location, corner):
    rng = np.random.default_rng(0)
    frames = np.full((32, 2, 40, 40), 7, np.uint8)
    out = NoiseSquareStates(alpha=0.25, location=location)(frames, rng)
    sides = set()
    for f in out:
        changed = np.argwhere((f != 7).any(axis=0))
        lo, hi = changed.min(axis=0), changed.max(axis=0)  # (y, x) of the noise square
        if corner is None:  # centred: as far from the top / left as from the bottom / right
            assert np.all(np.abs(lo - (39 - hi)) <= 2)
        else:  # touches the named corner's two edges (a noise pixel may equal 7: slack 1)
            assert np.all(np.where(corner, hi >= 38, lo <= 1))
        sides.add(int(hi[0] - lo[0]))
    assert len(sides) > 5  # the side is still drawn per frame
    with pytest.raises(ConfigError, match="location must be one of"):
        NoiseSquareStates(location="left")


def test_make_ood_source_auto():
    kw = dict(obs_shape=(4,), low=CP_LOW, high=-CP_LOW)
    assert isinstance(make_ood_source("auto", env_id="uaq/Chain-v0", **kw), ChainStates)
    assert isinstance(make_ood_source("auto", env_id="X", std=(1, 1, 1, 1), **kw), GaussianStates)
    assert make_ood_source("none", env_id="X", **kw) is None
    with pytest.raises(ConfigError, match="ood_std"):
        make_ood_source("gaussian", env_id="X", **kw)
    with pytest.raises(ConfigError, match="image"):
        make_ood_source("noise_square", env_id="X", **kw)


def test_uniform_source_has_the_gaussians_std_and_the_bounds():
    import numpy as np

    from uaq_monitor.train.ood import make_ood_source

    src = make_ood_source("uniform", env_id="CartPole-v1", obs_shape=(4,),
                          low=np.array([-4.8, -np.inf, -0.418, -np.inf]),
                          high=np.array([4.8, np.inf, 0.418, np.inf]),
                          std=(2.0, 5.0, 0.2, 5.0))  # fmt: skip
    x = src(np.zeros((20_000, 4), np.float32), np.random.default_rng(0))
    assert x.dtype == np.float32 and x.shape == (20_000, 4)
    assert np.abs(x[:, 1]).max() <= np.sqrt(3) * 5.0
    np.testing.assert_allclose(x[:, [1, 3]].std(axis=0), [5.0, 5.0], rtol=0.03)
    assert np.abs(x[:, 2]).max() <= 0.418 + 1e-6  # clamped to the pole-angle bound
    assert abs(np.mean(np.abs(x[:, 2]) > 0.3)) > 0.05  # uniform mass near the bound


def test_anchored_states_keep_some_dimensions_of_their_replay_state():
    from uaq_monitor.train.ood import AnchoredStates, MixedStates

    rng = np.random.default_rng(0)
    id_obs = rng.normal(0, 0.05, (4000, 4)).astype(np.float32)
    out = AnchoredStates(GaussianStates((2.0, 5.0, 0.2, 5.0), CP_LOW, -CP_LOW))(id_obs, rng)
    assert out.shape == id_obs.shape and out.dtype == np.float32
    kept = out == id_obs
    assert kept.any(axis=1).mean() > 0.8  # most keep at least one dimension as it was
    assert (~kept).any(axis=1).all()  # every state is changed somewhere
    assert out[:, 0].max() <= 4.8 and out[:, 2].min() >= -0.418  # clamped
    src = make_ood_source("mixed", env_id="CartPole-v1", obs_shape=(4,), low=CP_LOW,
                          high=-CP_LOW, std=(2.0, 5.0, 0.2, 5.0))  # fmt: skip
    assert isinstance(src, MixedStates)
    mixed = src(id_obs[:101], rng)
    assert mixed.shape == (101, 4)
    # the second half is anchored: each of its states keeps some of its replay state's values
    assert (mixed[51:] == id_obs[51:101]).any(axis=1).mean() > 0.8
    assert (mixed[:51] == id_obs[:51]).any(axis=1).mean() < 0.05
