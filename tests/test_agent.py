"""The agent: the motion transformer's size, the authors' Keras weights, memory and policies."""

import glob
import pathlib

import numpy as np
import pytest
import torch

from flappy_dist.agent import FrameMemory, MotionTransformer, load_keras_weights, load_model
from flappy_dist.agent.ensemble import Ensemble
from flappy_dist.agent.keras import read_h5
from flappy_dist.agent.policy import boltzmann, fleet_rungs, greedy, ladder, temperature
from flappy_dist.agent.weights import (
    WeightsError,
    from_bytes,
    model_from_record,
    model_record,
    to_bytes,
)
from flappy_dist.config import ActorConfig, ModelConfig, load

MODELS = pathlib.Path(__import__("flappy_bird_gymnasium").__file__).parent / "assets" / "model"
LIDAR_FILES = sorted(glob.glob(str(MODELS / "LIDAR_*.h5")))


def test_the_paper_model_has_the_papers_parameter_count():
    model = MotionTransformer(load("configs/paper.yaml").model)
    assert sum(p.numel() for p in model.parameters()) == 1_081_347


def keras_forward(path, frames: np.ndarray) -> np.ndarray:
    """The Keras model of an .h5 file, by hand from Keras' layer semantics, in float64."""
    w, layers = read_h5(path)
    w = {k: v.astype(np.float64) for k, v in w.items()}

    def dense(x, name):
        return x @ w[f"{name}/kernel"] + w[f"{name}/bias"]

    def layer_norm(x, name):
        mean, var = x.mean(-1, keepdims=True), x.var(-1, keepdims=True)
        return (x - mean) / np.sqrt(var + 1e-6) * w[f"{name}/gamma"] + w[f"{name}/beta"]

    def gelu(x):
        from math import erf

        return 0.5 * x * (1 + np.vectorize(erf)(x / np.sqrt(2)))

    pe = "positional_embedding/positional_embedding"
    x = dense(frames, f"{pe}/dense") + w[f"{pe}/position"]
    for encoder, (n1, n2, mha, d1, d2) in (
        (
            "encoder",
            (
                "layer_normalization",
                "layer_normalization_1",
                "multi_head_attention",
                "dense_1",
                "dense_2",
            ),
        ),
        (
            "encoder_1",
            (
                "layer_normalization_2",
                "layer_normalization_3",
                "multi_head_attention_1",
                "dense_3",
                "dense_4",
            ),
        ),
    ):
        g = f"{encoder}/{encoder}"
        h = layer_norm(x, f"{g}/{n1}")
        a = f"{g}/{mha}"
        q = np.einsum("btd,dnh->btnh", h, w[f"{a}/query/kernel"]) + w[f"{a}/query/bias"]
        k = np.einsum("btd,dnh->btnh", h, w[f"{a}/key/kernel"]) + w[f"{a}/key/bias"]
        v = np.einsum("btd,dnh->btnh", h, w[f"{a}/value/kernel"]) + w[f"{a}/value/bias"]
        scores = np.einsum("bqnh,bknh->bnqk", q, k) / np.sqrt(q.shape[-1])
        p = np.exp(scores - scores.max(-1, keepdims=True))
        p /= p.sum(-1, keepdims=True)
        attended = np.einsum("bnqk,bknh->bqnh", p, v)
        out = np.einsum("btnh,nhd->btd", attended, w[f"{a}/attention_output/kernel"])
        x = x + out + w[f"{a}/attention_output/bias"]
        h = layer_norm(x, f"{g}/{n2}")
        x = x + dense(gelu(dense(h, f"{g}/{d1}")), f"{g}/{d2}")
    if "global_average_pooling1d" in layers:
        x = x.mean(1)
    elif "global_max_pooling1d" in layers:
        x = x.max(1)
    else:
        x = x[:, -1]
    value, advantage = dense(x, "dense_5/dense_5"), dense(x, "dense_6/dense_6")
    return value + advantage - advantage.mean(1, keepdims=True)


def test_all_nine_lidar_weight_files_are_there():
    assert len(LIDAR_FILES) == 9


@pytest.mark.parametrize("path", LIDAR_FILES, ids=lambda p: pathlib.Path(p).stem)
def test_keras_weights_give_the_q_values_of_the_keras_model(path):
    model = load_keras_weights(path)
    frames = np.random.default_rng(0).random((8, model.config.frames, 180))
    expected = keras_forward(path, frames)
    with torch.no_grad():
        # In float64 the mapping of every weight is checked to far below 1e-5 ...
        exact = model.double()(torch.from_numpy(frames)).numpy()
        # ... and float32, as the actors run it, is off by rounding only (~3e-5 relative).
        single = model.float()(torch.from_numpy(frames.astype(np.float32))).numpy()
    np.testing.assert_allclose(exact, expected, atol=1e-5, rtol=0)
    np.testing.assert_allclose(single, expected, atol=1e-4, rtol=1e-4)


def test_paper_names_resolve_and_unknown_ones_list_the_known():
    model = load_model("paper:LIDAR_t-1_12steps")
    assert (model.config.frames, model.config.reduction) == (12, "last")
    with pytest.raises(WeightsError, match="known: LIDAR_AVG_12steps"):
        load_model("paper:LIDAR_nope")
    with pytest.raises(WeightsError, match="no such file"):
        load_model("/nonexistent/model.pt")


def test_model_bytes_round_trip_exactly():
    model = MotionTransformer(ModelConfig(frames=4, embed_dim=16, num_heads=2, head_dim=8))
    again = from_bytes(to_bytes(model))
    assert again.config == model.config
    for a, b in zip(model.state_dict().values(), again.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(WeightsError, match="not a flappy-dist model or learner checkpoint"):
        from_bytes(b"not a model")


def test_an_ensemble_plays_the_mean_of_its_members_q_values_and_round_trips():
    config = ModelConfig(frames=4, embed_dim=16, num_heads=2, head_dim=8)
    torch.manual_seed(0)
    members = [MotionTransformer(config).eval() for _ in range(3)]
    ensemble = Ensemble(members)
    frames = torch.rand(5, 4, 180)
    with torch.no_grad():
        q = ensemble(frames)
        torch.testing.assert_close(q, sum(m(frames) for m in members) / 3)
        assert not torch.allclose(q, members[0](frames))  # not one member's
        again = from_bytes(to_bytes(ensemble))
        assert isinstance(again, Ensemble) and len(again.members) == 3
        assert torch.equal(again(frames), q)
    with pytest.raises(ValueError, match=r"these see T = \[4, 8\]: give models of one T"):
        Ensemble([members[0], MotionTransformer(ModelConfig(frames=8, embed_dim=16))])
    with pytest.raises(ValueError, match="two members or more, not 1"):
        Ensemble(members[:1])
    with pytest.raises(ValueError, match="no one attention map"):
        ensemble(frames, [])
    with pytest.raises(WeightsError, match="x.pt: an ensemble's members are not a list"):
        model_from_record({"members": 3}, "x.pt")
    with pytest.raises(WeightsError, match="x.pt, member 1: not a flappy-dist model"):
        model_from_record({"members": [model_record(members[0]), {}]}, "x.pt")


def test_the_committed_pair_is_the_shipped_model_and_one_more_run():
    pair = load_model("flappy_dist/assets/cpu-2x60min.pt")
    shipped = load_model("flappy_dist/assets/cpu-60min.pt")
    assert isinstance(pair, Ensemble) and len(pair.members) == 2
    first, second = (m.state_dict() for m in pair.members)
    assert all(torch.equal(first[k], v) for k, v in shipped.state_dict().items())
    assert not all(torch.equal(second[k], v) for k, v in shipped.state_dict().items())


def test_frame_memory_pads_with_the_first_frame_and_keeps_the_newest_last():
    memory = FrameMemory(2, 3, size=1)
    memory.reset(slice(None), np.array([[1.0], [10.0]]))
    memory.push(np.array([[2.0], [20.0]]))
    assert memory.frames[:, :, 0].tolist() == [[1, 1, 2], [10, 10, 20]]
    memory.reset(np.array([False, True]), np.array([[30.0]]))
    memory.push(np.array([[3.0], [31.0]]))
    assert memory.frames[:, :, 0].tolist() == [[1, 2, 3], [30, 30, 31]]


def test_boltzmann_samples_softmax_of_q_over_temperature():
    q = np.tile([[0.0, 0.3]], (200_000, 1))
    rng = np.random.default_rng(1)
    for temp in (0.1, 1.0):
        share = boltzmann(q, temp, rng).mean()
        assert abs(share - 1 / (1 + np.exp(-0.3 / temp))) < 0.005
    assert greedy(np.array([[1.0, 2.0], [3.0, -1.0]])).tolist() == [1, 0]


def test_temperature_decays_per_env_step_to_its_floor():
    config = ActorConfig(temp_init=0.5, temp_min=0.01, temp_decay=0.99)
    assert temperature(0, config) == 0.5
    assert temperature(10, config) == pytest.approx(0.5 * 0.99**10)
    assert temperature(10_000, config) == 0.01


def test_boltzmann_takes_a_temperature_per_row_and_zero_is_greedy():
    q = np.tile([[0.0, 0.3], [0.3, 0.0]], (100_000, 1))
    temps = np.tile([1.0, 0.0], 100_000)
    actions = boltzmann(q, temps, np.random.default_rng(2))
    assert abs(actions[0::2].mean() - 1 / (1 + np.exp(-0.3))) < 0.005  # softmax at 1.0
    assert (actions[1::2] == 0).all()  # greedy: the larger Q, always


def test_the_ladder_spans_the_fleet_geometrically_with_greedy_rungs_last():
    config = ActorConfig(exploration="ladder", temp_init=0.2, temp_min=0.002, ladder_greedy=2)
    rungs = ladder(8, config)
    np.testing.assert_allclose(rungs[:6], 0.2 * 0.01 ** (np.arange(6) / 5))
    assert rungs[-2:].tolist() == [0.0, 0.0]
    assert ladder(1, config).tolist() == [0.2]  # a fleet of one env explores
    assert ladder(2, config).tolist() == [0.2, 0.0]
    # 2 actors of 4 envs: each takes every other rung, so each spans the whole ladder
    assert fleet_rungs(4, 0, 2).tolist() == [0, 2, 4, 6]
    assert fleet_rungs(4, 1, 2).tolist() == [1, 3, 5, 7]
    together = np.sort(np.concatenate([fleet_rungs(4, k, 2) for k in range(2)]))
    assert together.tolist() == list(range(8))


def test_episodes_are_scored_by_rung_and_a_bad_temperature_is_refused():
    from flappy_dist.proto import replay_pb2
    from flappy_dist.replay.server.episodes import RUNG_RECENT, EpisodeLog

    log = EpisodeLog()
    log.add([replay_pb2.Episode(score=s, exploration=0.2) for s in range(30)])
    log.add([replay_pb2.Episode(score=50, exploration=0.0), replay_pb2.Episode(score=70)])
    reported, recent, rungs = log.info()
    assert reported == 32 and len(recent) == 32
    hot, greedy = rungs  # hottest first
    assert (hot.exploration, hot.episodes, hot.recent) == (0.2, 30, RUNG_RECENT)
    assert hot.recent_mean_score == np.mean(range(10, 30)) and hot.recent_max_score == 29
    assert (greedy.exploration, greedy.episodes, greedy.recent_mean_score) == (0.0, 2, 60.0)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="exploration must be a temperature >= 0"):
            log.add([replay_pb2.Episode(exploration=bad)])
    assert log.info()[0] == 32
