"""``flappy-dist analyze --compare``: how firmly checkpoints decide, and where they part, on the
same frame stacks (docs/results.md, "What a fall is").

The first checkpoint plays greedily (episodes from ``seed``, as eval's) for a budget of env
steps; every checkpoint then rates each frame stack it saw. Per checkpoint: its mean greedy Q,
its share of flaps, the median |Q(flap) - Q(no flap)| (the gap a few updates must cross to
flip a decision) over all stacks and over those where the player flaps, the share of steps on
which it would act as the player did, overall and over the last CRASH_WINDOW steps before each
of the player's crashes, and its median gap where it would act otherwise.
"""

import numpy as np

from flappy_dist.agent.model import MotionTransformer
from flappy_dist.analysis.evaluate import ALL_EPISODES, CRASHES, play_episodes, q_values

CRASH_WINDOW = 8  # steps before a crash that count as leading to it
SMALL_GAP = 0.1  # a flap decided by less than this is "close"
RATED_ROWS = 4096  # stacks per forward pass when rating


def compare(models: dict[str, MotionTransformer], steps: int, seed: int, envs: int = 16) -> dict:
    """``models``: label -> model, the first one plays. ValueError if their frames differ."""
    (player_label, player), *_ = models.items()
    for label, model in models.items():
        if model.config.frames != player.config.frames:
            raise ValueError(
                f"{label} sees T = {model.config.frames} frames, {player_label} T = "
                f"{player.config.frames}: compare checkpoints that see as many frames"
            )
    stacks, places = [], []

    def observe(episodes, lengths, frames, q) -> None:
        stacks.append(frames)  # eval's copy of the playing rows, not its memory
        places.append(np.stack([episodes, lengths], axis=1))

    records = play_episodes(
        player, range(ALL_EPISODES), None, seed, envs=envs, steps=steps, observe=observe
    )
    frames, (episode, step) = np.concatenate(stacks), np.concatenate(places).T
    ends = {r["episode"]: r["steps"] for r in records if r["cause"] in CRASHES}
    crash_ends = np.array([ends.get(int(e), -1) for e in episode])
    before_crash = (crash_ends >= 0) & (step >= crash_ends - CRASH_WINDOW)
    rated = {label: _rate(model, frames) for label, model in models.items()}
    flaps = rated[player_label][:, 1] > rated[player_label][:, 0]
    rows = [_row(label, q, flaps, before_crash) for label, q in rated.items()]
    return {
        "player": player_label,
        "seed": seed,
        "steps": len(frames),
        "episodes": len(records),
        "crashes": len(ends),
        "stacks_before_crashes": int(before_crash.sum()),
        "checkpoints": rows,
    }


def _rate(model: MotionTransformer, frames: np.ndarray) -> np.ndarray:
    model.eval()
    return np.concatenate(
        [q_values(model, frames[i : i + RATED_ROWS]) for i in range(0, len(frames), RATED_ROWS)]
    )


def _median(values: np.ndarray) -> float | None:
    return float(np.median(values)) if len(values) else None


def _row(label: str, q: np.ndarray, player_flaps: np.ndarray, before_crash: np.ndarray) -> dict:
    gap = np.abs(q[:, 1] - q[:, 0])
    flaps = q[:, 1] > q[:, 0]
    same = flaps == player_flaps
    return {
        "checkpoint": label,
        "mean_q": float(q.max(axis=1).mean()),
        "flap_share": float(flaps.mean()),
        "gap_median": float(np.median(gap)),
        "gap_median_at_flaps": _median(gap[player_flaps]),
        "close_flap_share": float((gap[player_flaps] < SMALL_GAP).mean())
        if player_flaps.any()
        else None,
        "agreement": float(same.mean()),
        "agreement_before_crashes": float(same[before_crash].mean())
        if before_crash.any()
        else None,
        "gap_median_where_apart": _median(gap[~same]),
    }


def table(result: dict) -> str:
    """The comparison as a Markdown table, a row per checkpoint."""

    def cell(value, spec: str) -> str:
        return "-" if value is None else format(value, spec)

    lines = [
        f"{result['player']} played {result['steps']:,} steps ({result['episodes']} episodes, "
        f"{result['crashes']} crashes) from seed {result['seed']}; every checkpoint rated its "
        "frame stacks:",
        "",
        "| checkpoint | mean Q | flaps | median gap | at the player's flaps | of them < "
        f"{SMALL_GAP:g} | acts as the player | in the {CRASH_WINDOW} steps before a crash "
        "| median gap where apart |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["checkpoints"]:
        lines.append(
            f"| {r['checkpoint']} | {r['mean_q']:.3f} | {r['flap_share']:.3f} "
            f"| {r['gap_median']:.4f} | {cell(r['gap_median_at_flaps'], '.4f')} "
            f"| {cell(r['close_flap_share'], '.3f')} | {r['agreement']:.4f} "
            f"| {cell(r['agreement_before_crashes'], '.3f')} "
            f"| {cell(r['gap_median_where_apart'], '.4f')} |"
        )
    return "\n".join(lines)
