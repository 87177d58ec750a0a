"""``flappy-dist analyze --checkpoint``: what the motion transformer learned, as the paper's
Figs 8-12 show it, for any model.

- ``embedding-similarity.png``: cosine similarity of the trained timestep (position)
  embeddings, t-(T-1) ... t (Figs 8-9).
- ``attention.gif`` and ``attention-entering.png``, ``attention-in.png``,
  ``attention-leaving.png``: the game with its rays beside each layer's attention matrix
  (query timestep down, attended timestep across; heads averaged, and each head with
  ``heads``) along one greedy episode, and when the bird enters, crosses and leaves a gap
  (Figs 10-12 and the paper's video).
- ``qvalues.png``: Q(idle), Q(flap) and the action chosen along that episode, pipes marked.

The episode is the one ``flappy-dist eval --seed SEED --episodes 1`` plays (the same Q-values).
"""

import dataclasses
import math
import pathlib

import numpy as np
import torch

from flappy_dist.agent.memory import FrameMemory
from flappy_dist.agent.model import MotionTransformer
from flappy_dist.agent.policy import greedy
from flappy_dist.analysis.evaluate import q_values
from flappy_dist.analysis.plot import pyplot
from flappy_dist.env import FlappyBirdEnv
from flappy_dist.env.constants import LIDAR_ORIGIN_X, PIPE_VEL_X, PIPE_WIDTH, PLAYER_X

GIF_STEPS_PER_FRAME = 2  # 15 frames per second, as `flappy-dist play`
MOMENTS = ("entering", "in", "leaving")


def timestep_labels(frames: int) -> list[str]:
    return [f"t-{frames - 1 - i}" if i < frames - 1 else "t" for i in range(frames)]


def embedding_similarity(model: MotionTransformer) -> np.ndarray:
    """(T, T) cosine similarity of the position embeddings of timesteps t-(T-1) ... t."""
    position = model.position.detach()[0].double()
    unit = position / position.norm(dim=1, keepdim=True).clamp_min(1e-12)
    return (unit @ unit.T).numpy()


@dataclasses.dataclass
class Episode:
    """One greedy episode, step by step: what the bird saw and what the model made of it.

    Index s is the state before the s-th action: ``frames[s]`` (rendered), ``attention[s]``
    (layers, heads, T, T), ``q[s]`` (idle, flap), ``actions[s]``, ``scores[s]`` (pipes passed
    so far) and ``pipe_x[s]`` (the pipes' left edges). ``ended``: the crash, "limit" (the
    episode's steps ran out) or "score_limit"."""

    seed: int
    frames: list
    attention: np.ndarray
    q: np.ndarray
    actions: np.ndarray
    scores: np.ndarray
    pipe_x: np.ndarray
    ended: str

    @property
    def passed(self) -> list[int]:
        """Steps at whose state one more pipe had been passed than before."""
        return [int(s) for s in np.flatnonzero(np.diff(self.scores) > 0) + 1]


@torch.no_grad()
def record_episode(
    model: MotionTransformer, seed: int = 0, steps: int = 600, private_zone: int | None = 15
) -> Episode:
    """Play one greedy episode (seeded as eval's episode 0 with this seed) for at most
    ``steps`` actions, keeping every state's frame, attention and Q-values."""
    model.eval()
    env = FlappyBirdEnv(private_zone=private_zone, render_mode="rgb_array", render_lidar=True)
    obs, info = env.reset(seed=seed)
    memory = FrameMemory(1, model.config.frames)
    memory.reset(slice(None), obs[None])
    frames, attention, qs, actions, scores, pipes = [], [], [], [], [], []
    ended = "limit"
    for _ in range(steps):
        layers: list = []
        q = q_values(model, memory.frames, layers)
        action = int(greedy(q)[0])
        frames.append(env.render())
        attention.append(np.stack([a[0].numpy() for a in layers]))
        qs.append(q[0])
        actions.append(action)
        scores.append(info["score"])
        pipes.append(np.trunc(env.game.pipe_x[0]))
        obs, _, terminated, truncated, info = env.step(action)
        memory.push(obs[None])
        if terminated or truncated:
            ended = info.get("crash", "score_limit")
            break
    return Episode(
        seed,
        frames,
        np.stack(attention),
        np.stack(qs),
        np.array(actions),
        np.array(scores),
        np.stack(pipes),
        ended,
    )


def gap_moments(episode: Episode, frames: int) -> dict[str, int]:
    """Steps at which the bird enters, crosses and leaves one gap: that of the first pipe passed
    once the memory holds no padding (its nose reaches the pipe; the pipe is scored; its tail
    clears the pipe). Without such a pipe: a quarter, half and three quarters of the episode."""
    last = len(episode.actions) - 1
    passed = [s for s in episode.passed if s >= frames] or episode.passed
    if not passed:
        return dict(zip(MOMENTS, (last // 4, last // 2, 3 * last // 4), strict=True))
    scored = passed[0]
    # The pipe scored at that step is the first one whose right edge is not behind the bird.
    xs = episode.pipe_x[scored]
    left = float(xs[np.argmax(xs + PIPE_WIDTH > PLAYER_X)])
    speed = -PIPE_VEL_X
    entering = scored - math.floor((LIDAR_ORIGIN_X - left) / speed)
    leaving = scored + math.floor((left + PIPE_WIDTH - PLAYER_X) / speed) + 1
    return {"entering": max(entering, 0), "in": scored, "leaving": min(leaving, last)}


def draw_similarity(similarity: np.ndarray, out: pathlib.Path, title: str) -> pathlib.Path:
    plt = pyplot()
    frames = len(similarity)
    labels = timestep_labels(frames)
    figure, ax = plt.subplots(figsize=(max(6.0, 1.6 + 0.45 * frames), 1.2 + 0.45 * frames))
    image = ax.imshow(similarity, cmap="viridis", vmin=min(0.0, similarity.min()), vmax=1.0)
    for i in range(frames):
        for j in range(frames):
            value = similarity[i, j]
            ax.text(
                j, i, f"{value:.2f}", ha="center", va="center", fontsize=6,
                color="black" if value > 0.6 else "white",
            )  # fmt: skip
    ax.set_xticks(range(frames), labels, rotation=90)
    ax.set_yticks(range(frames), labels)
    ax.set_title(f"{title}\ncosine similarity of timestep embeddings")
    figure.colorbar(image, ax=ax, fraction=0.046)
    figure.tight_layout()
    figure.savefig(out, dpi=100)
    plt.close(figure)
    return out


def _matrices(attention: np.ndarray, heads: bool, short: bool = False):
    """(label, T x T) per layer: the heads' mean, then each head with ``heads``."""
    shown = []
    for layer, weights in enumerate(attention, start=1):
        name = f"L{layer}" if short else f"layer {layer}"
        shown.append((f"{name} mean" if short else f"{name}, heads averaged", weights.mean(0)))
        if heads:
            shown += [
                (f"{name} h{h}" if short else f"{name}, head {h}", w)
                for h, w in enumerate(weights, start=1)
            ]
    return shown


def draw_still(
    episode: Episode, step: int, moment: str, heads: bool, out: pathlib.Path, title: str
) -> pathlib.Path:
    """The game at ``step`` beside its attention matrices, labelled like the paper's."""
    plt = pyplot()
    matrices = _matrices(episode.attention[step], heads)
    layers = len(episode.attention[step])
    columns = len(matrices) // layers
    frames = episode.attention.shape[-1]
    labels = timestep_labels(frames)
    figure = plt.figure(figsize=(3 + 3.3 * columns, 1.0 + 3.2 * layers))
    grid = figure.add_gridspec(layers, columns + 1, width_ratios=[0.9] + [1] * columns)
    game = figure.add_subplot(grid[:, 0])
    game.imshow(episode.frames[step])
    game.set_axis_off()
    q = episode.q[step]
    game.set_title(
        f"step {step}, {episode.scores[step]} pipes\nQ idle {q[0]:.2f}, flap {q[1]:.2f}: "
        f"{'flap' if episode.actions[step] else 'idle'}",
        fontsize=9,
    )
    ticks = range(0, frames, max(1, frames // 8))
    for k, (label, matrix) in enumerate(matrices):
        ax = figure.add_subplot(grid[k // columns, 1 + k % columns])
        image = ax.imshow(matrix, cmap="inferno", vmin=0.0)
        ax.set_title(label, fontsize=9)
        ax.set_xticks(ticks, [labels[i] for i in ticks], rotation=90, fontsize=7)
        ax.set_yticks(ticks, [labels[i] for i in ticks], fontsize=7)
        ax.set_xlabel("attended timestep", fontsize=8)
        ax.set_ylabel("query timestep", fontsize=8)
        figure.colorbar(image, ax=ax, fraction=0.046)
    when = f"{moment} the gap" if episode.passed else f"no pipe passed, the {moment} still"
    figure.suptitle(f"{title}: {when} (brighter: more attention)")
    figure.tight_layout()
    figure.savefig(out, dpi=80)
    plt.close(figure)
    return out


def write_gif(episode: Episode, heads: bool, out: pathlib.Path) -> pathlib.Path:
    """Every GIF_STEPS_PER_FRAME-th state: the game, and its matrices as coloured tiles (each
    scaled to its own maximum), with the step, the Q-values and the action written under."""
    from PIL import Image, ImageDraw

    colours = (pyplot().get_cmap("inferno")(np.linspace(0, 1, 256))[:, :3] * 255).astype(np.uint8)
    game_height, width = episode.frames[0].shape[:2]
    layers, frames = episode.attention.shape[1], episode.attention.shape[-1]
    columns = len(_matrices(episode.attention[0], heads)) // layers
    cell = max(1, min((game_height // layers - 18) // frames, 720 // columns // frames))
    tile = cell * frames
    height = max(game_height, 18 + layers * (tile + 18))  # many layers: taller than the game
    images = []
    for step in range(0, len(episode.actions), GIF_STEPS_PER_FRAME):
        canvas = np.full((height, width + 8 + columns * (tile + 8), 3), 255, dtype=np.uint8)
        canvas[:game_height, :width] = episode.frames[step]
        panel = canvas[:, width:]
        labels = []
        for k, (label, matrix) in enumerate(_matrices(episode.attention[step], heads, True)):
            top, left = 18 + (k // columns) * (tile + 18), 8 + (k % columns) * (tile + 8)
            shade = np.round(255 * matrix / max(matrix.max(), 1e-12)).astype(np.intp)
            panel[top : top + tile, left : left + tile] = np.kron(
                colours[shade], np.ones((cell, cell, 1), dtype=np.uint8)
            )
            labels.append(((left, top - 14), label))
        image = Image.fromarray(canvas)
        draw = ImageDraw.Draw(image)
        for xy, label in labels:
            draw.text((xy[0] + width, xy[1]), label, fill=(0, 0, 0))
        draw.text(
            (width + 8, height - 14),
            f"rows: query, columns: attended; {timestep_labels(frames)[0]} ... t",
            fill=(0, 0, 0),
        )
        q = episode.q[step]
        draw.text(
            (6, game_height - 40),
            f"step {step}, {episode.scores[step]} pipes\nQ idle {q[0]:.2f}  flap {q[1]:.2f}"
            f"  -> {'flap' if episode.actions[step] else 'idle'}",
            fill=(0, 0, 0),
        )
        images.append(image.quantize(64, dither=Image.Dither.NONE))  # a third of the bytes
    images[0].save(
        out,
        save_all=True,
        append_images=images[1:],
        duration=round(1000 * GIF_STEPS_PER_FRAME / 30),
        loop=0,
    )
    return out


def draw_qvalues(
    episode: Episode, moments: dict[str, int], out: pathlib.Path, title: str
) -> pathlib.Path:
    plt = pyplot()
    steps = np.arange(len(episode.actions))
    figure, ax = plt.subplots(figsize=(11, 4))
    ax.plot(steps, episode.q[:, 0], label="Q(idle)", linewidth=1)
    ax.plot(steps, episode.q[:, 1], label="Q(flap)", linewidth=1)
    low = episode.q.min()
    flaps = steps[episode.actions == 1]
    ax.plot(flaps, np.full(len(flaps), low), "|", color="black", label="flap chosen")
    for k, step in enumerate(episode.passed):
        ax.axvline(
            step, color="green", alpha=0.4, linewidth=1, label="pipe passed" if not k else None
        )
    top, bottom = ax.get_ylim()[1], ax.get_ylim()[0]
    for k, (moment, step) in enumerate(moments.items()):
        ax.axvline(step, color="purple", linestyle=":", linewidth=1)
        y = top - (k + 0.2) * (top - bottom) * 0.06
        ax.text(step, y, f" {moment}", color="purple", fontsize=8, va="top")
    ax.set_xlabel("step")
    ax.set_ylabel("Q-value")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(
        f"{title}: one greedy episode (seed {episode.seed}), {episode.scores[-1]} pipes, "
        f"{len(steps)} steps, ended by {episode.ended}"
    )
    figure.tight_layout()
    figure.savefig(out, dpi=100)
    plt.close(figure)
    return out


def analyze_model(
    model: MotionTransformer,
    out: pathlib.Path,
    title: str,
    seed: int = 0,
    steps: int = 600,
    heads: bool = False,
    private_zone: int | None = 15,
) -> list[pathlib.Path]:
    """Every figure of this module for ``model``, written into ``out``; returns the files."""
    written = [
        draw_similarity(embedding_similarity(model), out / "embedding-similarity.png", title)
    ]
    episode = record_episode(model, seed, steps, private_zone)
    moments = gap_moments(episode, model.config.frames)
    written += [
        draw_still(episode, step, moment, heads, out / f"attention-{moment}.png", title)
        for moment, step in moments.items()
    ]
    written.append(write_gif(episode, heads, out / "attention.gif"))
    written.append(draw_qvalues(episode, moments, out / "qvalues.png", title))
    return written
