"""``flappy-dist analyze --eval``: eval --out files, shards merged, as the paper's Figs 13-14.

- ``crashes.png``: where each crash touched the obstacle, on a drawing of one pipe pair (x from
  the pipe's left edge, y from the gap's centre, up positive), one colour per series (Fig 14).
- ``scores.png``: the score histograms of the series on one figure, log-scaled bins (Fig 13).

A series is one evaluation: the files that share checkpoint, env, seed, score limit, private
zone and episode count are its shards (``eval --shard K/N``, of one split or several) and
must hold every episode once.
"""

import dataclasses
import json
import pathlib

import numpy as np

from flappy_dist.analysis.evaluate import CAUSES, summary
from flappy_dist.analysis.plot import pyplot
from flappy_dist.env.constants import PIPE_GAP, PIPE_WIDTH

UPPER_END_PX = 5  # a crash this close under the upper pipe's bottom end counts as "at its end"
SERIES_KEYS = ("checkpoint", "reference_env", "seed", "score_limit", "private_zone")


class EvalFileError(ValueError):
    """An eval file that cannot be read, or shards that do not make a whole evaluation."""


@dataclasses.dataclass
class Series:
    label: str
    result: dict  # flappy_dist.analysis.evaluate.summary of every episode, plus SERIES_KEYS
    shards: list[str]  # "K/N" of each part

    @property
    def records(self) -> list[dict]:
        return self.result["per_episode"]

    def upper_end_share(self) -> float | None:
        """Share of the crashes that hit the upper pipe's bottom end (its last UPPER_END_PX)."""
        crashes = [r for r in self.records if "contact" in r]
        if not crashes:
            return None
        return sum(map(_at_upper_end, crashes)) / len(crashes)


def _read(path: str) -> list[dict]:
    """The eval results in ``path``: one JSON object (eval --out), or one per line (JSON Lines,
    as `kubectl logs` of the eval Job's pods gives them)."""
    try:
        text = pathlib.Path(path).read_text()
    except OSError as error:
        raise EvalFileError(f"{path}: {error.strerror}") from None
    try:
        results = [json.loads(text)]
    except json.JSONDecodeError as whole:
        results = []
        for number, line in enumerate(text.splitlines(), start=1):
            if line.strip():
                try:
                    results.append(json.loads(line))
                except json.JSONDecodeError as error:
                    where = f"line {number}" if results else f"line {whole.lineno}"
                    message = error.msg if results else whole.msg
                    raise EvalFileError(f"{path}: not JSON ({message}, {where})") from None
    for data in results:
        problem = _problem(data)
        if problem:
            raise EvalFileError(f"{path}: not a `flappy-dist eval --out` result: {problem}")
    return results


def _problem(data) -> str | None:
    """What makes ``data`` other than an eval result this module can draw, or None."""
    if not isinstance(data, dict):
        return "not a JSON object"
    missing = [k for k in (*SERIES_KEYS, "total_episodes", "shard", "per_episode") if k not in data]
    if missing:
        return f"no {', '.join(missing)}"
    if not isinstance(data["checkpoint"], str) or not _is_int(data["total_episodes"], 1):
        return "checkpoint must be a string and total_episodes a whole number >= 1"
    if any(not isinstance(data[k], (str, int, float, type(None))) for k in SERIES_KEYS):
        return f"{', '.join(SERIES_KEYS)} must be plain values"
    index, _, count = str(data["shard"]).partition("/")
    if not (index.isdigit() and count.isdigit() and int(index) < int(count)):
        return f"shard {data['shard']!r} is not K/N with K < N"
    records = data["per_episode"]
    if not isinstance(records, list) or not records:
        return "per_episode must be a non-empty list of episode records"
    for record in records:
        if not (
            isinstance(record, dict)
            and _is_int(record.get("episode"), 0)
            and _is_int(record.get("score"), 0)
            and _is_int(record.get("steps"), 0)
            and record.get("cause") in CAUSES
        ):
            return f"an episode record without episode, score, steps or cause: {record!r:.80}"
        contact = record.get("contact")
        if record["cause"] != "limit" and not (
            isinstance(contact, dict)
            and all(isinstance(contact.get(k), (int, float)) for k in "xy")
        ):
            return f"episode {record['episode']} crashed but has no contact (an older eval? rerun)"
    return None


def _is_int(value, least: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= least


def load_series(paths: list[str]) -> list[Series]:
    """The evaluations in ``paths``, in the order their first file comes, shards merged."""
    groups: dict[tuple, list[tuple[str, dict]]] = {}
    for path in paths:
        for data in _read(path):
            key = (*(data[k] for k in SERIES_KEYS), data["total_episodes"])
            groups.setdefault(key, []).append((path, data))
    return [_merge(files) for files in groups.values()]


def _merge(files: list[tuple[str, dict]]) -> Series:
    """One series of shards whose episodes are 0 to total_episodes - 1, each once: of one split
    (0/3, 1/3, 2/3) or of several (0/2 with 1/4 and 3/4, as episodes K, K + N, ... make them)."""
    first = files[0][1]
    names = ", ".join(dict.fromkeys(path for path, _ in files))
    records = sorted(
        (r for _, data in files for r in data["per_episode"]), key=lambda r: r["episode"]
    )
    total = first["total_episodes"]
    played = [r["episode"] for r in records]
    if played != list(range(total)):
        missing = sorted(set(range(total)) - set(played))
        twice = sorted({e for e, f in zip(played, played[1:], strict=False) if e == f})
        beyond = sorted(e for e in set(played) if e >= total)
        raise EvalFileError(
            f"{names}: an evaluation of {total} episodes needs each once, in shards "
            f"{', '.join(data['shard'] for _, data in files)}: "
            + "; ".join(
                f"{what} {_episodes(found)}"
                for what, found in (
                    ("missing", missing),
                    ("given twice", twice),
                    (f"past {total - 1}", beyond),
                )
                if found
            )
        )
    limit = first["score_limit"]
    label = (
        f"{first['checkpoint'].rstrip('/').split('/')[-1]}"
        + (" (authors' env)" if first["reference_env"] else "")
        + (f", limit {limit}" if limit else ", no limit")
    )
    result = {k: first[k] for k in SERIES_KEYS} | summary(records)
    return Series(label, result, [data["shard"] for _, data in files])


def _episodes(numbers: list[int]) -> str:
    """Episode numbers for a message: the first ten, and how many more."""
    shown = ", ".join(map(str, numbers[:10]))
    return f"episode{'s' if len(numbers) > 1 else ''} {shown}" + (
        f" and {len(numbers) - 10} more" if len(numbers) > 10 else ""
    )


def _at_upper_end(record: dict) -> bool:
    return record["cause"] == "upper_pipe" and record["contact"]["y"] <= PIPE_GAP / 2 + UPPER_END_PX


def draw_crashes(series: list[Series], out: pathlib.Path) -> pathlib.Path:
    """Left: the contact points over one pipe pair drawn to scale (ground contacts where they
    happened). Right: where along the upper pipe's bottom end, as a share of all crashes."""
    plt = pyplot()
    from matplotlib.patches import Rectangle

    figure, (ax, along) = plt.subplots(
        1, 2, figsize=(11, 9), gridspec_kw={"width_ratios": [1.2, 1]}
    )
    half = PIPE_GAP / 2
    for bottom in (half, -half - 400):
        ax.add_patch(Rectangle((0, bottom), PIPE_WIDTH, 400, color="#63ab34", alpha=0.35))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    bins = np.arange(0, PIPE_WIDTH + 4, 4)
    for k, s in enumerate(series):
        colour = colours[k % len(colours)]
        crashes = [r for r in s.records if "contact" in r]
        share = s.upper_end_share()
        causes = ", ".join(f"{c.replace('_', ' ')} {n}" for c, n in s.result["crashes"].items())
        label = f"{s.label}, {s.result['episodes']} episodes:\n{causes}"
        if share is not None:
            label += f"; {share:.0%} at the upper pipe's end"
        ax.scatter(
            [r["contact"]["x"] for r in crashes],
            [r["contact"]["y"] for r in crashes],
            s=14, alpha=0.6, color=colour, label=label,
        )  # fmt: skip
        at_end = [r["contact"]["x"] for r in crashes if _at_upper_end(r)]
        if at_end:
            weights = np.full(len(at_end), 100 / len(crashes))
            along.hist(at_end, bins=bins, weights=weights, histtype="step", color=colour)
    ax.axhline(0, color="grey", linewidth=0.5, linestyle=":")
    ax.text(PIPE_WIDTH / 2, half + 8, "upper pipe", ha="center", fontsize=8)
    ax.text(PIPE_WIDTH / 2, -half - 16, "lower pipe", ha="center", fontsize=8)
    ax.set_xlim(-60, PIPE_WIDTH + 60)
    ys = [r["contact"]["y"] for s in series for r in s.records if "contact" in r]
    ax.set_ylim(min([-half - 40, *ys]) - 10, max([half + 60, *ys]) + 10)
    ax.set_aspect("equal")
    ax.set_xlabel("x from the pipe's left edge (px)")
    ax.set_ylabel("y from the gap's centre, up (px); ground crashes at the ground")
    ax.set_title("Where the bird crashed")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), fontsize=7)
    along.set_xlim(0, PIPE_WIDTH)
    along.set_xlabel("x along the upper pipe's bottom end (px from its left edge)")
    along.set_ylabel("crashes (% of the series' crashes), 4 px bins")
    along.set_title(f"At the upper pipe's end (the last {UPPER_END_PX} px above the gap)")
    along.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(out, dpi=100)
    plt.close(figure)
    return out


def draw_scores(series: list[Series], out: pathlib.Path) -> pathlib.Path:
    """Share of episodes per log-spaced score bin, a step line per series (0 counts as 1)."""
    plt = pyplot()
    top = max(max(s.result["max_score"] for s in series), 10)
    bins = np.geomspace(1, top * 1.05, 30)
    figure, ax = plt.subplots(figsize=(9, 4.5))
    for s in series:
        scores = np.maximum(np.array(s.result["scores"]), 1)
        weights = np.full(len(scores), 100 / len(scores))
        ax.hist(
            scores, bins=bins, weights=weights, histtype="step", linewidth=1.5,
            label=f"{s.label}: {s.result['episodes']} episodes, mean "
            f"{s.result['mean_score']:.1f}, max {s.result['max_score']}",
        )  # fmt: skip
    ax.set_xscale("log")
    ax.set_xlabel("pipes passed (log-scaled bins; 0 counted as 1)")
    ax.set_ylabel("episodes (%)")
    ax.set_title("Score histogram")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(out, dpi=100)
    plt.close(figure)
    return out


def describe(s: Series) -> str:
    result, share = s.result, s.upper_end_share()
    causes = ", ".join(f"{c} {n}" for c, n in result["crashes"].items() if n)
    end = f"; {share:.0%} of crashes at the upper pipe's end" if share is not None else ""
    shards = f" ({len(s.shards)} shards)" if len(s.shards) > 1 else ""
    return (
        f"{s.label}{shards}: {result['episodes']} episodes, mean {result['mean_score']:.1f}, "
        f"max {result['max_score']}; ended by: {causes}{end}"
    )
