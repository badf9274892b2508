"""Random streams: one helper, one registry of purposes; the streams are the ones every recorded dataset used."""

import numpy as np
import pytest

from gvf_data.layouts import episode_rng
from gvf_data.seeds import PURPOSES, named_seed, stream


def test_streams_are_the_ones_recorded_datasets_and_results_were_drawn_with():
    # the salts the stages used before the helper: a dataset or result of an older gvf is drawn the same
    legacy = {("episode", (5,)): [3, 5, sum(map(ord, "episode"))], ("retry2", (5,)): [3, 5, sum(map(ord, "episode/attempt2"))],
              ("split", ()): [3, 1], ("task", ()): [3, 7], ("planner", ()): [3, 1234],
              ("train", ()): 3}  # the trainers' bare seed
    for (purpose, index), entropy in legacy.items():
        assert np.array_equal(stream(3, purpose, *index).random(4), np.random.default_rng(entropy).random(4)), purpose
    assert np.array_equal(episode_rng(3, 5, 2).random(4), stream(3, "retry2", 5).random(4))


def test_purposes_never_share_a_stream_and_an_unknown_one_is_named():
    assert len(set(PURPOSES.values())) == len(PURPOSES)
    draws = {p: stream(0, p, *([] if p == "train" else [1])).random() for p in PURPOSES}
    assert len(set(draws.values())) == len(PURPOSES)
    assert stream(0, "episode", 1).random() != stream(0, "episode", 2).random() != stream(1, "episode", 1).random()
    with pytest.raises(KeyError, match="unknown random-stream purpose 'epsiode'; valid purposes: episode, retry1"):
        stream(0, "epsiode", 1)
    with pytest.raises(ValueError, match="the 'train' stream takes no index"):
        stream(0, "train", 1)  # [0, 1] would be the split's stream
    assert named_seed("seen_sweep_t_rake", 2) == named_seed("seen_sweep_t_rake", 0) + 2 != named_seed("seen_wipe_brush", 2)
