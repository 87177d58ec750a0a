"""The learner's train step and checkpoints: the loss, the schedule, an exact resume."""

import copy
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from flappy_dist.config import load
from flappy_dist.learner import (
    Learner,
    learning_rate_factor,
    load_checkpoint,
    log_cosh,
    newest_checkpoint,
)


def batches(config, count, seed=0):
    rng = np.random.default_rng(seed)
    b, t = config.learner.batch_size, config.model.frames
    for _ in range(count):
        yield {
            "obs": rng.random((b, t, 180), dtype=np.float32),
            "next_obs": rng.random((b, t, 180), dtype=np.float32),
            "action": rng.integers(0, 2, b),
            "reward": rng.choice([-1.0, 0.1, 1.0], b).astype(np.float32),
            "terminal": rng.random(b) < 0.1,
        }


def test_log_cosh_is_stable_and_right():
    x = torch.tensor([-1000.0, -2.0, 0.0, 0.5, 1000.0], dtype=torch.float64)
    expected = [
        1000 - math.log(2),
        math.log(math.cosh(2)),
        0,
        math.log(math.cosh(0.5)),
        1000 - math.log(2),
    ]
    assert torch.allclose(log_cosh(x), torch.tensor(expected, dtype=torch.float64))


def test_learning_rate_warms_up_linearly_then_decays_to_zero():
    assert learning_rate_factor(0, 10, 0.0) == pytest.approx(0.1)
    assert learning_rate_factor(9, 10, 0.0) == pytest.approx(1.0)
    assert learning_rate_factor(60, 10, 0.5) == pytest.approx(0.5)
    assert learning_rate_factor(110, 10, 1.0) == pytest.approx(0.0)
    assert learning_rate_factor(110, 10, 1.5) == pytest.approx(0.0)


@pytest.mark.parametrize(
    "budget, at, rate, progress",
    [
        # a step budget: warm-up over 10 steps, then the cosine over the other 100
        (["learner.train_steps=110"], (0, 0.0), 0.1, 0.0),
        (["learner.train_steps=110"], (60, 1e6), 0.5, 60 / 110),  # time does not count
        (["learner.train_steps=110"], (110, 0.0), 0.0, 1.0),
        # a time budget: the cosine spans the minutes, whatever the steps
        (["learner.train_steps=null", "learner.train_minutes=2"], (5, 0.0), 0.6, 0.0),
        (["learner.train_steps=null", "learner.train_minutes=2"], (10**6, 60.0), 0.5, 0.5),
        (["learner.train_steps=null", "learner.train_minutes=2"], (20, 120.0), 0.0, 1.0),
        # both: whichever is further along
        (["learner.train_steps=110", "learner.train_minutes=2"], (60, 90.0), 0.1464, 0.75),
    ],
)
def test_the_schedule_spans_the_budget_in_steps_or_minutes(budget, at, rate, progress):
    config = load("tests/tiny.yaml", ["learner.learning_rate=1.0", *budget])
    learner = Learner(config, torch.device("cpu"))
    learner.step, learner.trained_s = at
    assert learner.learning_rate() == pytest.approx(rate, abs=1e-4)
    assert learner.progress() == pytest.approx(progress)
    assert learner.done() == (progress >= 1.0)


def test_no_weight_decay_on_biases_norms_and_position():
    learner = Learner(load("tests/tiny.yaml"), torch.device("cpu"))
    decayed, kept = (g["params"] for g in learner.optimizer.param_groups)
    names = {id(p): n for n, p in learner.model.named_parameters()}
    assert all(names[id(p)].endswith("weight") and "norm" not in names[id(p)] for p in decayed)
    assert {names[id(p)] for p in kept} >= {"position", "embed.bias", "blocks.0.mlp_norm.weight"}


def test_the_train_step_learns_a_fixed_target():
    config = load("tests/tiny.yaml", ["learner.learning_rate=0.003", "learner.train_steps=400"])
    learner = Learner(config, torch.device("cpu"))
    batch = next(batches(config, 1))
    batch["terminal"][:] = True  # y = r: a regression the network must fit
    first = learner.train_step(batch)["loss"]
    for _ in range(300):
        last = learner.train_step(batch)["loss"]
    assert last < 0.2 * first


def hand_step(learner, batch, n_step: int = 1, double: bool = False, weights=None):
    """One train step written out from the definitions, on copies of the learner's networks:
    the loss (each row's weighed by ``weights``, if given; with learner.advantage_learning a,
    each target less a times the EMA network's max Q(obs) - Q(obs, action)), the online
    network's gradient after the global clip, the EMA network after; and each row's |TD
    error|."""
    cfg = learner.config.learner
    online, ema = copy.deepcopy(learner.model), copy.deepcopy(learner.ema)
    obs, next_obs = torch.as_tensor(batch["obs"]), torch.as_tensor(batch["next_obs"])
    rewards = np.asarray(batch["reward"], np.float64).reshape(len(obs), n_step)
    terminals = np.asarray(batch["terminal"]).reshape(len(obs), n_step)
    actions = np.asarray(batch["action"]).reshape(len(obs), -1)[:, 0]
    with torch.no_grad():
        next_values = ema(next_obs).double().numpy()
        choices = online(next_obs).argmax(1).numpy() if double else next_values.argmax(1)
    targets = []
    for i in range(len(obs)):  # sum_k gamma^k r_k up to the first terminal, else bootstrap
        y, discount = 0.0, 1.0
        for k in range(n_step):
            y += discount * rewards[i, k]
            discount *= cfg.gamma
            if terminals[i, k]:
                break
        else:
            y += discount * next_values[i, choices[i]]
        targets.append(y)
    with torch.no_grad():
        values = ema(obs).double().numpy()
    shortfall = values.max(1) - values[np.arange(len(obs)), actions]
    targets = np.array(targets) - cfg.advantage_learning * shortfall
    q = online(obs)[torch.arange(len(obs)), torch.as_tensor(actions)]
    x = torch.tensor(targets, dtype=torch.float64) - q.double()
    rows = torch.log(torch.cosh(x))
    loss = (rows if weights is None else rows * torch.as_tensor(weights)).mean()
    loss.backward()
    hand_step.errors = x.detach().abs().numpy()
    grads = [p.grad.double() for p in online.parameters()]
    norm = torch.sqrt(sum((g**2).sum() for g in grads)).item()
    scale = min(1.0, cfg.global_clipnorm / (norm + 1e-6))
    return loss.item(), [g * scale for g in grads], ema, online


@pytest.mark.parametrize(
    "n_step, double, advantage_learning",
    [(1, False, 0.0), (3, False, 0.0), (1, True, 0.0), (3, True, 0.0), (3, False, 0.9)],
)
def test_the_train_step_is_the_td_target_the_ema_update_and_the_clip(
    n_step, double, advantage_learning
):
    """Against hand_step on a tiny network whose EMA differs from the online one, on rows
    with and without terminal steps: the target's gamma, (1 - terminal), the EMA network's
    value of the next state (the online network's choice with double DQN), advantage
    learning's correction, the global clip (in AdamW's first moment), and tau."""
    config = load(
        "tests/tiny.yaml",
        [f"learner.n_step={n_step}", f"learner.double={str(double).lower()}"]
        + ["learner.gamma=0.9", "learner.tau=0.25", "learner.global_clipnorm=0.01"]
        + [f"learner.advantage_learning={advantage_learning}"],
    )
    learner = Learner(config, torch.device("cpu"))
    with torch.no_grad():  # an EMA network unlike the online one, as during training
        for p in learner.ema.parameters():
            p.add_(torch.randn_like(p) * 0.5)
    rng = np.random.default_rng(0)
    b, t = 16, config.model.frames
    shape = (b,) if n_step == 1 else (b, n_step)
    batch = {
        "obs": rng.random((b, t, 180), dtype=np.float32),
        "next_obs": rng.random((b, t, 180), dtype=np.float32),
        "action": rng.integers(0, 2, shape),
        "reward": rng.choice([-1.0, 0.1, 1.0], shape).astype(np.float32),
        "terminal": rng.random(shape) < 0.3,
    }
    flags = batch["terminal"].reshape(b, -1)
    assert flags.any(axis=1).sum() >= 3 and (~flags.any(axis=1)).sum() >= 3  # both kinds
    loss, grads, ema_before, online_before = hand_step(learner, batch, n_step, double)
    metrics = learner.train_step(batch)
    assert metrics["loss"] == pytest.approx(loss, rel=1e-5)
    beta1 = learner.optimizer.param_groups[0]["betas"][0]
    for p, g in zip(learner.model.parameters(), grads, strict=True):
        moment = learner.optimizer.state[p]["exp_avg"]
        torch.testing.assert_close(moment.double(), (1 - beta1) * g, rtol=1e-4, atol=1e-9)
    for new, old, online in zip(
        learner.ema.parameters(), ema_before.parameters(), learner.model.parameters(), strict=True
    ):
        torch.testing.assert_close(new, old + 0.25 * (online - old), rtol=1e-5, atol=1e-6)
    assert any(  # the online network moved: the EMA update above used the new one
        not torch.equal(a, b)
        for a, b in zip(learner.model.parameters(), online_before.parameters(), strict=True)
    )


def test_a_prioritized_step_weighs_rows_by_importance_and_gives_new_priorities():
    """(N P(i))^-b / max weighs each row's loss, b at its start (nothing trained yet); the new
    priorities are |TD error| + epsilon. Uniform draws (P = 1/N) weigh every row 1."""
    settings = "{priority_exponent: 0.6, importance_exponent: [0.5, 1.0], epsilon: 0.01}"
    config = load("tests/tiny.yaml", [f"learner.prioritized={settings}"])
    assert config.tables[0].sampler == "prioritized"
    assert config.tables[0].priority_exponent == 0.6
    learner = Learner(config, torch.device("cpu"))
    batch = next(batches(config, 1))
    b = len(batch["obs"])
    probability = np.random.default_rng(1).dirichlet(np.ones(b))
    batch |= {"probability": probability, "table_size": np.full(b, 500, np.int64)}
    weights = (500 * probability) ** -0.5
    loss, grads, _, _ = hand_step(learner, batch, weights=weights / weights.max())
    assert learner.train_step(batch)["loss"] == pytest.approx(loss, rel=1e-5)
    np.testing.assert_allclose(learner.new_priorities.numpy(), hand_step.errors + 0.01, rtol=1e-5)
    uniform = Learner(config, torch.device("cpu"))
    batch["probability"] = np.full(b, 1 / 500)
    unweighed, _, _, _ = hand_step(uniform, batch)
    assert uniform.train_step(batch)["loss"] == pytest.approx(unweighed, rel=1e-5)


def test_the_step_reports_how_often_it_sees_an_item_before_a_crash():
    """crash_share: the batch's share of items whose n steps reach a terminal one;
    table_crash_share: the table's share estimated from the draw (each item weighted by
    1 / its probability, so items drawn often by priority do not inflate it); q_before_crash:
    the mean Q of those items (absent from a batch without one)."""
    settings = "{priority_exponent: 0.6, importance_exponent: [0.5, 1.0], epsilon: 0.01}"
    config = load("tests/tiny.yaml", ["learner.n_step=3", f"learner.prioritized={settings}"])
    learner = Learner(config, torch.device("cpu"))
    b, t = 8, config.model.frames
    terminal = np.zeros((b, 3), dtype=bool)
    terminal[0, 2] = terminal[1, 0] = True  # items 0 and 1 reach a crash, in step 3 and 1
    rng = np.random.default_rng(2)
    batch = {
        "obs": rng.random((b, t, 180), dtype=np.float32),
        "next_obs": rng.random((b, t, 180), dtype=np.float32),
        "action": np.zeros((b, 3), dtype=np.int64),
        "reward": np.full((b, 3), 0.1, dtype=np.float32),
        "terminal": terminal,
        # the two crash items drawn 4x as likely as the rest, as a prioritized draw would
        "probability": np.array([4, 4, 1, 1, 1, 1, 1, 1]) / 1000.0,
        "table_size": np.full(b, 1000, np.int64),
    }
    with torch.no_grad():
        q = learner.model(torch.as_tensor(batch["obs"]))[:, 0]
    metrics = learner.train_step(batch)
    assert metrics["crash_share"] == pytest.approx(2 / 8)
    # weights 1/4, 1/4 and six 1: (0.5) / (6.5)
    assert metrics["table_crash_share"] == pytest.approx(0.5 / 6.5)
    assert metrics["q_before_crash"] == pytest.approx(q[:2].mean().item(), rel=1e-5)
    batch["terminal"] = np.zeros((b, 3), dtype=bool)
    assert "q_before_crash" not in learner.train_step(batch)


def test_a_resumed_learner_continues_as_if_never_stopped(tmp_path):
    config = load("tests/tiny.yaml", ["model.dropout=0.1"])  # dropout: the RNG state matters
    data = list(batches(config, 30))
    torch.manual_seed(0)
    straight = Learner(config, torch.device("cpu"))
    for batch in data:
        straight.train_step(batch)

    torch.manual_seed(0)
    first = Learner(config, torch.device("cpu"))
    for batch in data[:12]:
        first.train_step(batch)
    path = first.save(tmp_path)
    assert newest_checkpoint(tmp_path) == path
    torch.manual_seed(123)  # a fresh process: other weights, other RNG state
    resumed = Learner(config, torch.device("cpu"))
    resumed.load_state(load_checkpoint(path))
    assert resumed.step == 12
    for batch in data[12:]:
        resumed.train_step(batch)
    for net in ("model", "ema"):
        ours = getattr(resumed, net).state_dict()
        for name, value in getattr(straight, net).state_dict().items():
            assert torch.equal(ours[name], value), f"{net}.{name}"
    assert resumed.learning_rate() == straight.learning_rate()


def test_the_weight_average_is_the_ema_network_after_each_update_from_its_share_on(tmp_path):
    """learner.average_from 0.5 of 30 updates: the mean of the EMA weights after updates 15 to
    30 (16 of them), in the checkpoint, and a resumed learner goes on averaging from it."""
    config = load("tests/tiny.yaml", ["learner.train_steps=30", "learner.average_from=0.5"])
    data = list(batches(config, 30))
    learner = Learner(config, torch.device("cpu"))
    after = []
    for batch in data:
        learner.train_step(batch)
        after.append({k: v.clone() for k, v in learner.ema.state_dict().items()})
        if learner.step == 20:
            path = learner.save(tmp_path)
            assert learner.averaged == 6 and load_checkpoint(path)["averaged"] == 6
    assert learner.averaged == 16
    for name, value in learner.average.state_dict().items():
        expected = torch.stack([a[name] for a in after[14:]]).mean(dim=0)
        torch.testing.assert_close(value, expected, rtol=1e-5, atol=1e-6)
    resumed = Learner(config, torch.device("cpu"))
    resumed.load_state(load_checkpoint(path))
    for batch in data[20:]:
        resumed.train_step(batch)
    assert resumed.averaged == 16
    for name, value in learner.average.state_dict().items():
        torch.testing.assert_close(resumed.average.state_dict()[name], value)
    none = Learner(load("tests/tiny.yaml", ["learner.train_steps=30"]), torch.device("cpu"))
    none.train_step(data[0])
    assert none.average is None and "average" not in none.state()


def test_only_the_newest_three_checkpoints_are_kept(tmp_path):
    learner = Learner(load("tests/tiny.yaml"), torch.device("cpu"))
    for step in range(5):
        learner.step = step
        learner.save(tmp_path)
    assert [p.name for p in sorted(tmp_path.glob("learner-*.pt"))] == [
        f"learner-{s:09d}.pt" for s in (2, 3, 4)
    ]


def test_resume_refuses_another_model_or_a_finished_run_with_a_message(tmp_path):
    config = load("tests/tiny.yaml")
    learner = Learner(config, torch.device("cpu"))
    learner.step = config.learner.train_steps  # a finished run
    learner.save(tmp_path / "checkpoints")

    def resume(*args):
        return subprocess.run(
            [
                sys.executable,
                "-m",
                "flappy_dist",
                "learner",
                "--resume",
                "--run-dir",
                str(tmp_path),
                "--server",
                "127.0.0.1:1",
                *args,
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )

    other = resume("--config", "cpu")
    assert other.returncode == 2 and "Traceback" not in other.stderr
    assert "was trained with model" in other.stderr and "size mismatch" not in other.stderr
    finished = resume("--config", "tests/tiny.yaml")
    assert finished.returncode == 2 and "finished at step 150" in finished.stderr
    assert "learner.train_steps" in finished.stderr


def test_learner_seed_makes_the_initial_networks_the_same():
    def weights(seed: int) -> list[torch.Tensor]:
        config = load("tests/tiny.yaml", [f"learner.seed={seed}"])
        return list(Learner(config, torch.device("cpu")).model.state_dict().values())

    first, second, other = weights(7), weights(7), weights(8)
    assert all(torch.equal(a, b) for a, b in zip(first, second, strict=True))
    assert not all(torch.equal(a, c) for a, c in zip(first, other, strict=True))


@pytest.mark.parametrize(
    "switches",
    [["learner.bf16=true"], pytest.param(["learner.compile=true"], marks=pytest.mark.slow)],
)
def test_the_gpu_switches_train_on_the_cpu_too(switches, tmp_path):
    """bf16 autocast and torch.compile (gpu.yaml's switches) run the same train step: the
    fixed target is learnt, and the checkpoint holds the plain modules' weights."""
    config = load("tests/tiny.yaml", ["learner.learning_rate=0.003", *switches])
    learner = Learner(config, torch.device("cpu"))
    batch = next(batches(config, 1))
    batch["terminal"][:] = True
    first = learner.train_step(batch)["loss"]
    for _ in range(150):
        last = learner.train_step(batch)["loss"]
    assert last < 0.3 * first
    state = load_checkpoint(learner.save(tmp_path))
    plain = Learner(load("tests/tiny.yaml"), torch.device("cpu"))
    plain.load_state(state)
    for mine, theirs in zip(plain.model.parameters(), learner.model.parameters(), strict=True):
        assert torch.equal(mine, theirs)


def test_gpu_yaml_is_the_paper_model_on_cuda_with_bf16_compile_and_a_time_budget():
    import dataclasses

    gpu, paper = load("gpu"), load("paper")
    assert gpu.model == paper.model
    # the paper's table, but for its items looking n_step ahead
    (table,) = gpu.tables
    assert table.signature.horizon == gpu.learner.n_step == 5
    assert dataclasses.replace(table.signature, horizon=1) == paper.tables[0].signature
    assert (gpu.learner.device, gpu.learner.bf16, gpu.learner.compile) == ("cuda", True, True)
    assert gpu.learner.batch_size == paper.learner.batch_size == 256
    assert (gpu.learner.train_minutes, gpu.learner.train_steps) == (60, 1_000_000)
    assert gpu.actor.exploration == "ladder"  # no temperature left hot by a short run
