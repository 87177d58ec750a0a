"""flappy-dist ablate: variants x seeds, each a real `flappy-dist run`, then one evaluation."""

import json
import subprocess
import sys

import pytest
from replay_helpers import flappy_dist

from flappy_dist.ablate import distribution_table, distributions, read_variants


@pytest.mark.slow
def test_ablate_runs_every_variant_and_seed_and_writes_the_table(tmp_path):
    variants = tmp_path / "variants.yaml"
    variants.write_text("base: []\nthree-step: [learner.n_step=3]\n")
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "-m", "flappy_dist", "ablate", "--config", "tests/tiny.yaml"]
        + ["--variants", str(variants), "--seeds", "3"]
        + ["--train-steps", "60", "--eval-steps", "2000"]
        + ["--final-candidates", "2", "--final-eval-steps", "3000"]
        + ["--eval-every-minutes", "0.05", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads((out / "ablation.json").read_text())
    runs = result["runs"]
    assert [(r["variant"], r["seed"]) for r in runs] == [("base", 3), ("three-step", 3)]
    for run in runs:
        assert "error" not in run, run
        assert run["crashes"] > 0  # 125 steps of each of 16 envs: a bird this new crashes
        assert run["train_steps"] == 60  # the budget in updates reached the run
        assert run["updates_per_s"] > 0 and run["env_steps_per_s"] > 0
        # best.pt is the final selection's winner, when it had candidates to choose from
        chosen = [int(r["train_step"]) for r in run["final"] if r["chosen"] == "1"]
        assert chosen in ([], [run["best_step"]]), run["final"]
        if run["final"]:  # the last checkpoint is the final table's last row
            value = run["final"][-1]["pipes_per_crash"]
            assert run["last_pipes_per_crash"] == (float(value) if value else None)
        config = (out / f"{run['variant']}-s{run['seed']}" / "config.yaml").read_text()
        assert f"seed: {run['seed']}" in config
    assert "n_step: 3" in (out / "three-step-s3" / "config.yaml").read_text()
    assert result["train_steps"] == 60 and result["minutes"] is None
    assert "| three-step | 3 |" in done.stdout and "| 60 in " in done.stdout
    assert (out / "ablation.png").is_file()
    assert result["variants"]["three-step"]["seeds"] == 1
    assert "| median pipes per crash |" in done.stdout and "| base | 1 |" in done.stdout
    again = subprocess.run(
        [sys.executable, "-m", "flappy_dist", "ablate", "--config", "tests/tiny.yaml"]
        + ["--variant", "base", "--seeds", "3", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert again.returncode == 2 and "already holds runs ['base']" in again.stderr
    assert "--resume" in again.stderr

    # --resume: what ablation.json holds is kept, a run that stopped part way (30 of its 60
    # updates) goes on from its checkpoints, and the table grows by it
    stopped = flappy_dist(
        "run", "--config", "tests/tiny.yaml", "--set", "learner.seed=4", "--seed", "4",
        "--train-steps", "30", "--port", "0", "--eval-every-minutes", "0.05",
        "--eval-steps", "400", "--final-candidates", "0", "--run-dir", str(out / "base-s4"),
        timeout=300,
    )  # fmt: skip
    assert stopped.returncode == 0, stopped.stdout + stopped.stderr
    same = ["--config", "tests/tiny.yaml", "--variant", "base", "--eval-steps", "2000"]
    same += ["--final-candidates", "2", "--final-eval-steps", "3000", "--out", str(out)]
    for extra, message in [
        (["--seeds", "3", "--train-steps", "61"], "was made with train_steps 60, not 61"),
        (["--seeds", "3", "--minutes", "1"], "was made with minutes None, not 1.0"),
        (["--seeds", "3", "--train-steps", "60", "--variant", "three-step", "learner.n_step=2"],
         "variant 'three-step' ran with --set ['learner.n_step=3'], not ['learner.n_step=2']"),
    ]:  # fmt: skip
        refused = flappy_dist("ablate", *same, *extra, "--resume", timeout=60)
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr
    before = (out / "ablation.json").read_text()
    resumed = flappy_dist(
        "ablate", *same, "--seeds", "3", "4", "--train-steps", "60", "--resume", timeout=900
    )
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "2 finished runs kept" in resumed.stdout and "run 3/3: base, seed 4" in resumed.stdout
    result = json.loads((out / "ablation.json").read_text())
    assert result["runs"][:2] == json.loads(before)["runs"]  # kept as they were, not run again
    assert [(r["variant"], r["seed"]) for r in result["runs"]] == [
        ("base", 3), ("three-step", 3), ("base", 4)
    ]  # fmt: skip
    added = result["runs"][2]
    assert "error" not in added and added["resumed"] and added["train_steps"] == 60
    learner_log = (out / "base-s4" / "logs" / "learner.log").read_text()
    assert "at step 30" in learner_log and "finished at step 60" in learner_log
    assert result["variants"]["base"]["seeds"] == 2

    # the README's kind of test: each best.pt on the same episodes, as `eval --episodes` plays them
    tested = tmp_path / "tested"
    done = flappy_dist(
        "ablate", "--config", "tests/tiny.yaml", "--variant", "base", "--seeds", "3",
        "--train-steps", "60", "--final-candidates", "0", "--test-episodes", "6",
        "--test-score-limit", "4", "--test-seed", "70", "--eval-every-minutes", "0.05",
        "--out", str(tested), timeout=900,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    result = json.loads((tested / "ablation.json").read_text())
    assert result["eval"] == {"episodes": 6, "seed": 70, "limit": 4}
    (run,) = result["runs"]
    played = flappy_dist(
        "eval", "--checkpoint", str(tested / "base-s3/best.pt"), "--episodes", "6",
        "--score-limit", "4", "--seed", "70", "--json",
    )  # fmt: skip
    assert played.returncode == 0, played.stderr
    alone = json.loads(played.stdout)
    assert (run["pipes"], run["crashes"], run["mean_score"]) == (
        alone["pipes"], alone["crashes_total"], alone["mean_score"]
    )  # fmt: skip


def test_a_variants_file_is_checked_with_a_message(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("base: learner.n_step=3\n")
    with pytest.raises(ValueError, match="variant 'base': expected a list of key=value"):
        read_variants(bad)
    with pytest.raises(ValueError, match="cannot read .*nowhere.yaml"):
        read_variants(tmp_path / "nowhere.yaml")
    refused = subprocess.run(
        [sys.executable, "-m", "flappy_dist", "ablate", "--variant", "x", "learner.n_step=0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert "n_step must be >= 1" in refused.stderr
    for extra, message in [
        (["--test-seed", "5"], "--test-score-limit and --test-seed go with --test-episodes"),
        (["--test-episodes", "5", "--eval-steps", "100"], "--eval-steps or --test-episodes, not"),
    ]:
        refused = flappy_dist(
            "ablate", "--variant", "x", *extra, "--out", str(tmp_path / "unused"), timeout=60
        )
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr
        assert not (tmp_path / "unused").exists()  # refused before any run
    refused = flappy_dist("ablate", "--variant", "x", "--resume", timeout=60)
    assert refused.returncode == 2 and "give --out OUT" in refused.stderr, refused.stderr
    torn = tmp_path / "torn"
    torn.mkdir()
    (torn / "ablation.json").write_text('{"runs": [')
    refused = flappy_dist("ablate", "--variant", "x", "--resume", "--out", str(torn), timeout=60)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert f"cannot read {torn / 'ablation.json'}" in refused.stderr, refused.stderr


def test_each_variant_is_summed_up_as_a_distribution_over_its_seeds():
    """Median, worst and best of pipes per crash over a variant's seeds; a bird that never
    crashed ranks above every one that did; a failed run is counted apart, not as a zero."""
    runs = [(3, 400.0), (0, 1300.0), (1, 280.0), (2, None), (4, 900.0)]
    rows = [{"variant": "recipe", "seed": s, "pipes_per_crash": v} for s, v in runs]
    rows.append({"variant": "lever", "seed": 0, "pipes_per_crash": 50.0})
    rows.append({"variant": "lever", "seed": 1, "pipes_per_crash": 70.0})
    rows.append({"variant": "lever", "seed": 2, "error": "the run exited 1"})
    found = distributions(rows)
    assert found["recipe"] == {
        "seeds": 5, "failed": 0, "median": 900.0, "worst": 280.0, "best": float("inf")
    }  # fmt: skip
    assert found["lever"] == {"seeds": 2, "failed": 1, "median": 60.0, "worst": 50.0, "best": 70.0}
    text = distribution_table(rows)
    assert "| recipe | 5 | 900.0 | 280.0 | no crash |" in text
    assert "| lever | 2 (1 failed) | 60.0 | 50.0 | 70.0 |" in text
