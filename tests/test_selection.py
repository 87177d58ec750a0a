"""The end-of-run choice of best.pt: the in-run evaluations' best candidates play again on a
budget of their own, and the winner there is best.pt, whatever the in-run scores said."""

import csv
import json
import shutil

import torch

from flappy_dist import selection
from flappy_dist.config import load
from flappy_dist.curve import COLUMNS
from flappy_dist.learner import Learner

SHIPPED = "flappy_dist/assets/cpu-60min.pt"  # flies: no crash in a few thousand steps


def curve_row(checkpoint: str, step: int, pipes_per_crash: float) -> dict:
    row = dict.fromkeys(COLUMNS, "")
    row.update(checkpoint=checkpoint, train_step=step, pipes_per_crash=pipes_per_crash)
    row.update(pipes=int(pipes_per_crash * 2), crashes=2)
    return row


def write_curve(run_dir, rows) -> None:
    with open(run_dir / "curve.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, COLUMNS)
        writer.writeheader()
        writer.writerows(rows)


def untrained(path) -> None:
    """An untrained tiny model's learner checkpoint at ``path``: it crashes within ~50 steps."""
    saved = Learner(load("tests/tiny.yaml"), torch.device("cpu")).save(path.parent / "fresh")
    shutil.move(saved, path)


def test_a_checkpoint_ranked_lower_by_the_final_measure_is_not_chosen_for_its_in_run_score(
    tmp_path,
):
    """The in-run evaluations ranked an untrained bird first (a noisy 500 pipes per crash) and
    the last checkpoint, the shipped model, below it (10): played again on games of their own,
    the shipped model flies and the untrained one crashes at once, so best.pt is the last."""
    candidates = tmp_path / selection.CANDIDATES_DIR
    candidates.mkdir()
    untrained(candidates / "learner-000000100.pt")
    untrained(candidates / "learner-000000200.pt")
    (tmp_path / "checkpoints").mkdir()
    last = tmp_path / "checkpoints" / "learner-000000300.pt"
    shutil.copyfile(SHIPPED, last)
    write_curve(
        tmp_path,
        [
            curve_row("learner-000000100.pt", 100, 500.0),
            curve_row("learner-000000200.pt", 200, 50.0),  # third of three: not played again
            curve_row("learner-000000300.pt", 300, 10.0),
        ],
    )
    lines = []
    rows = selection.choose(tmp_path, last, 2, 8_000, lines.append)
    assert [r["checkpoint"] for r in rows] == ["learner-000000100.pt", "learner-000000300.pt"]
    assert [r["chosen"] for r in rows] == [0, 1]
    assert (tmp_path / "best.pt").read_bytes() == last.read_bytes()
    weak, strong = rows
    assert weak["in_run_pipes_per_crash"] == "500.0"
    # the weak bird stops once its crashes rank it; the strong one plays the whole budget
    assert weak["crashes"] >= selection.FINAL_CRASHES and weak["steps"] < 8_000
    assert strong["pipes"] > 50 and strong["steps"] >= 8_000
    written = list(csv.DictReader(open(tmp_path / selection.TABLE)))
    assert [r["chosen"] for r in written] == ["0", "1"]
    assert "best.pt: learner-000000300.pt" in lines[-1] and "| learner-000000300.pt |" in lines[-1]
    records = json.loads((tmp_path / "final" / "learner-000000100.json").read_text())
    assert len(records["per_episode"]) > 50  # every episode of the weak bird, for analyze --eval


def test_the_candidates_are_the_best_others_and_always_the_last():
    rows = [
        curve_row("learner-000000100.pt", 100, 30.0),
        curve_row("learner-000000200.pt", 200, 300.0),
        curve_row("learner-000000300.pt", 300, 3.0),
        curve_row("learner-000000400.pt", 400, 1.0),
    ]
    rows[2].update(pipes_per_crash="", pipes=40)  # no crash: above any bird that crashed
    last = "learner-000000400.pt"
    assert selection.candidates(rows, last, 3) == [
        "learner-000000300.pt",
        "learner-000000200.pt",
        last,
    ]
    assert selection.candidates(rows, last, 1) == [last]
    assert selection.candidates(rows[:1], last, 3) == ["learner-000000100.pt", last]
    # birds with no crash in the in-run budget: the later ones first, whatever their pipes
    for row in rows[:3]:
        row.update(pipes_per_crash="", pipes=1500 - row["train_step"])
    assert selection.candidates(rows, last, 3) == [
        "learner-000000300.pt",
        "learner-000000200.pt",
        last,
    ]


def test_the_run_keeps_copies_of_its_best_evaluated_checkpoints_only(tmp_path):
    evaluated = tmp_path / "evaluating.pt"
    evaluated.write_bytes(b"a")
    selection.keep_candidate(tmp_path, evaluated, "learner-1.pt", ["learner-1.pt"], 2)
    evaluated.write_bytes(b"b")
    selection.keep_candidate(
        tmp_path, evaluated, "learner-2.pt", ["learner-2.pt", "learner-1.pt"], 2
    )
    evaluated.write_bytes(b"c")  # the weakest of three: not kept
    ranked = ["learner-2.pt", "learner-1.pt", "learner-3.pt"]
    selection.keep_candidate(tmp_path, evaluated, "learner-3.pt", ranked, 2)
    evaluated.write_bytes(b"d")  # the best of four: learner-1 falls out
    ranked = ["learner-4.pt", "learner-2.pt", "learner-1.pt", "learner-3.pt"]
    selection.keep_candidate(tmp_path, evaluated, "learner-4.pt", ranked, 2)
    kept = {p.name: p.read_bytes() for p in (tmp_path / selection.CANDIDATES_DIR).iterdir()}
    assert kept == {"learner-4.pt": b"d", "learner-2.pt": b"b"}


def test_nothing_to_choose_from_one_candidate(tmp_path):
    (tmp_path / "checkpoints").mkdir()
    last = tmp_path / "checkpoints" / "learner-000000300.pt"
    untrained(last)
    write_curve(tmp_path, [curve_row(last.name, 300, 10.0)])
    assert selection.choose(tmp_path, last, 3, 1000, print) is None
    assert not (tmp_path / "best.pt").exists() and not (tmp_path / selection.TABLE).exists()


def test_the_weight_average_the_last_checkpoint_holds_is_a_candidate(tmp_path):
    """learner.average_from: the last checkpoint's weight average is played as one more
    candidate, and chosen when it flies better (here the shipped model's weights as the
    average of an untrained learner, whose own policy crashes at once)."""
    from flappy_dist.agent.weights import model_from_record

    learner = Learner(load("configs/cpu.yaml"), torch.device("cpu"))
    shipped = torch.load(SHIPPED, weights_only=True)
    learner.average = model_from_record(shipped, SHIPPED)
    learner.averaged = 7
    learner.step = 300
    last = learner.save(tmp_path / "checkpoints")
    write_curve(tmp_path, [curve_row(last.name, 300, 10.0)])
    rows = selection.choose(tmp_path, last, 3, 8_000, print)
    assert [r["checkpoint"] for r in rows] == [last.name, "average-000000300.pt"]
    assert [r["chosen"] for r in rows] == [0, 1]
    assert rows[1]["in_run_pipes_per_crash"] is None and rows[1]["train_step"] == 300
    best = torch.load(tmp_path / "best.pt", weights_only=True)
    assert best["averaged"] == 7 and best["step"] == 300
    for name, value in model_from_record(best, "best.pt").state_dict().items():
        assert torch.equal(value, shipped["policy"][name])
