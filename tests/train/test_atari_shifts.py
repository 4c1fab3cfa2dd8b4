"""The in-game Atari shifts: each does to the game or to the frames what it says, from when it
says, and the nominal game is untouched."""

import numpy as np
import pytest

pytest.importorskip("ale_py")
pytest.importorskip("cv2")

from uaq_monitor.envs.atari_shifts import (  # noqa: E402
    FRAME_FAULTS,
    atari_scenarios,
    make_atari_shifted,
    whole_game,
)

GAME = "PongNoFrameskip-v4"


def _play(scenario: str, onset: int, steps: int = 12) -> list[np.ndarray]:
    env = make_atari_shifted(GAME, scenario, onset, seed=0)
    obs, _ = env.reset(seed=7)
    frames = [obs]
    for _ in range(steps):
        obs, *_ = env.step(0)
        frames.append(obs)
    env.close()
    return frames


def test_pong_offers_its_other_mode_and_difficulties_sticky_actions_and_the_faults():
    names = atari_scenarios(GAME)
    assert names[:4] == ("mode-1", "difficulty-1", "difficulty-2", "difficulty-3")
    assert "sticky-0.25" in names and set(FRAME_FAULTS) <= set(names)
    assert whole_game("mode-1") and not whole_game("pixel-noise")


@pytest.mark.parametrize("fault", sorted(FRAME_FAULTS))
def test_a_frame_fault_starts_at_its_onset(fault):
    nominal, faulty = _play("none", 0), _play(fault, onset=5)
    for t in range(5):  # the same seed, the same frames before the onset
        assert np.array_equal(nominal[t], faulty[t]), t
    after = faulty[5:]
    assert all(f.dtype == np.uint8 and f.shape == (4, 84, 84) for f in after)
    if fault == "frozen-frame":
        assert all(np.array_equal(f, after[0]) for f in after)
    elif fault == "dropped-slot":
        assert all(not f[-1].any() for f in after)
        assert np.array_equal(after[-1][:-1], nominal[-1][:-1])
    elif fault == "brightness-0.5":
        assert np.array_equal(after[-1], nominal[-1] // 2)
    else:  # pixel noise
        diff = after[-1].astype(int) - nominal[-1].astype(int)
        assert 15 < diff.std() < 30


def test_game_settings_reach_the_emulator():
    for scenario, attribute, value in [("difficulty-3", "_game_difficulty", 3),
                                       ("mode-1", "_game_mode", 1)]:  # fmt: skip
        env = make_atari_shifted(GAME, scenario)
        env.reset(seed=0)
        assert getattr(env.unwrapped, attribute) == value
        env.close()
    for scenario, sticky in [("sticky-0.25", 0.25), ("none", 0.0)]:  # v4 ids: not sticky
        env = make_atari_shifted(GAME, scenario)
        assert env.unwrapped.ale.getFloat("repeat_action_probability") == sticky
        env.close()
    with pytest.raises(ValueError, match="unknown Atari scenario"):
        make_atari_shifted(GAME, "gravity-2")
