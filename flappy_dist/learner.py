"""The learner: trains the motion transformer on sampled batches, publishes its EMA weights.

The train step (SPEC section 2): Q(s, a) of the online network against the 1-step target
r + gamma (1 - terminal) max_a' Q_ema(s', a'), LogCosh loss, AdamW (no weight decay on biases,
LayerNorm or the position embedding), global gradient-norm clip, linear warm-up then cosine
decay to 0 at ``train_steps``; after every step the EMA network moves ``tau`` towards the
online one. The EMA network is what actors play with: it is published every
``publish_every_updates``, with metadata ``train_step`` and, once ``train_steps`` are done,
``stop=1``.

A checkpoint holds both networks, the optimizer, the scheduler, the step and torch's RNG
state, so ``--resume`` continues exactly where the run stopped. SIGTERM/SIGINT end the run
after the current update with a checkpoint (actors are not told to stop: a resumed learner
finds them still playing).
"""

import copy
import dataclasses
import math
import os
import pathlib
import time

import torch
from torch.nn import functional as F

from flappy_dist.agent.model import MotionTransformer
from flappy_dist.agent.weights import model_record, to_bytes
from flappy_dist.config import Config

CHECKPOINT_GLOB = "learner-*.pt"


class RunDirInUse(RuntimeError):
    """A new run was pointed at the run directory of another."""


class TableMismatch(RuntimeError):
    """The server's table does not hold what the learner's config trains on."""


KEEP_CHECKPOINTS = 3
SAMPLE_TIMEOUT_S = 600.0  # the rate limiter may hold sampling back this long (actors warming up)
POLL_S = 0.5  # how often a waiting learner looks at its stop flag


def log_cosh(x: torch.Tensor) -> torch.Tensor:
    """log(cosh(x)), without overflow for large |x|."""
    return x + F.softplus(-2.0 * x) - math.log(2.0)


def learning_rate_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def open_learner_sampler(client, cfg, device: torch.device, timeout: float):
    """The learner's batches: on the CPU from a sampler process (a sampler thread would slow the
    train step), on a GPU from a thread that decodes on the device."""
    from flappy_dist.replay.sampler import ProcessSampler

    if device.type == "cpu":
        return ProcessSampler(client, cfg.table, cfg.batch_size, cfg.prefetch, timeout)
    return client.sampler(cfg.table, cfg.batch_size, cfg.prefetch, timeout, device)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available here (use auto or cpu)")
    return torch.device(name)


class Learner:
    """The networks, the optimizer and the train step; no I/O but checkpoints."""

    def __init__(self, config: Config, device: torch.device):
        self.config, self.device = config, device
        cfg = config.learner
        if cfg.seed is not None:
            torch.manual_seed(cfg.seed)
        self.model = MotionTransformer(config.model).to(device)
        self.ema = copy.deepcopy(self.model).requires_grad_(False)
        # What the train step calls: the networks, compiled if the config asks (the modules
        # themselves stay as they are, for checkpoints and publishing).
        self.online, self.target = self.model, self.ema
        if cfg.compile:
            self.online, self.target = torch.compile(self.model), torch.compile(self.ema)
        decayed, kept = self.model.decay_groups()
        self.optimizer = torch.optim.AdamW(
            [
                {"params": decayed, "weight_decay": cfg.weight_decay},
                {"params": kept, "weight_decay": 0.0},
            ],
            lr=cfg.learning_rate,
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer,
            lambda step: learning_rate_factor(step, cfg.warmup_steps, cfg.train_steps),
        )
        self.step = 0
        self.version = 0  # of the last weights published

    def train_step(self, batch: dict) -> dict[str, float]:
        cfg = self.config.learner
        to = self.device
        obs = torch.as_tensor(batch["obs"], device=to)
        next_obs = torch.as_tensor(batch["next_obs"], device=to)
        action = torch.as_tensor(batch["action"], device=to).long()
        reward = torch.as_tensor(batch["reward"], device=to).float()
        terminal = torch.as_tensor(batch["terminal"], device=to).float()
        self.model.train()
        with torch.autocast(to.type, torch.bfloat16, enabled=cfg.bf16):
            q = self.online(obs).gather(1, action[:, None])[:, 0].float()
            with torch.no_grad():
                next_q = self.target(next_obs).amax(dim=1).float()
        target = reward + cfg.gamma * (1.0 - terminal) * next_q
        loss = log_cosh(target - q).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.global_clipnorm)
        self.optimizer.step()
        self.scheduler.step()
        with torch.no_grad():
            for ema, online in zip(self.ema.parameters(), self.model.parameters(), strict=True):
                ema.lerp_(online, cfg.tau)
        self.step += 1
        return {
            "loss": loss.item(),
            "q_mean": q.mean().item(),
            "grad_norm": grad_norm.item(),
            "learning_rate": self.scheduler.get_last_lr()[0],
        }

    def published_weights(self) -> bytes:
        return to_bytes(self.ema)

    def state(self) -> dict:
        return {
            **model_record(self.ema),  # "policy": what eval and the actors play with
            "online": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step,
            "version": self.version,
            "torch_rng": torch.get_rng_state(),
            "config": dataclasses.asdict(self.config.learner),
        }

    def load_state(self, state: dict) -> None:
        self.ema.load_state_dict(state["policy"])
        self.model.load_state_dict(state["online"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step, self.version = state["step"], state["version"]
        torch.set_rng_state(state["torch_rng"])

    def save(self, folder: pathlib.Path) -> pathlib.Path:
        """Write ``learner-STEP.pt`` atomically; keep the newest KEEP_CHECKPOINTS."""
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"learner-{self.step:09d}.pt"
        temporary = folder / f".{path.name}.tmp"
        torch.save(self.state(), temporary)
        os.replace(temporary, path)
        for old in sorted(folder.glob(CHECKPOINT_GLOB))[:-KEEP_CHECKPOINTS]:
            old.unlink()
        return path


def newest_checkpoint(folder: pathlib.Path) -> pathlib.Path | None:
    found = sorted(folder.glob(CHECKPOINT_GLOB))
    return found[-1] if found else None


def load_checkpoint(path: pathlib.Path) -> dict:
    return torch.load(path, weights_only=True, map_location="cpu")


class Progress:
    """Console line and TensorBoard scalars every ``log_every_updates``."""

    def __init__(self, run_dir: pathlib.Path, total: int, table: str, log):
        from torch.utils.tensorboard import SummaryWriter

        self.board = SummaryWriter(str(run_dir / "tensorboard"))
        self.total, self.table, self.log = total, table, log
        self.start_time, self.start_step = time.monotonic(), None
        self.last_time, self.last_step, self.last_reported = time.monotonic(), 0, 0

    def update(
        self, step: int, metrics: dict, info, batch_size: int, version: int, retries: int = 0
    ) -> None:
        now = time.monotonic()
        if self.start_step is None:
            self.start_time, self.start_step = now, step
            self.last_time, self.last_step = now, step
            return
        rate = (step - self.last_step) / max(now - self.last_time, 1e-9)
        overall = (step - self.start_step) / max(now - self.start_time, 1e-9)
        self.last_time, self.last_step = now, step
        scalars = {
            **metrics,
            "updates_per_s": rate,
            "samples_per_s": rate * batch_size,
            "param_version": version,
            "server_retries": retries,  # calls retried while the replay server was away
        }
        episodes = info.episodes
        new = min(episodes.reported - self.last_reported, len(episodes.recent))
        self.last_reported = episodes.reported
        scores = [e.score for e in episodes.recent[len(episodes.recent) - new :]] if new else []
        if scores:
            scalars["actor_mean_score"] = sum(scores) / len(scores)
            scalars["actor_max_score"] = max(scores)
        table = next(t for t in info.tables if t.name == self.table)
        scalars["table_size"] = table.size
        scalars["env_steps"] = table.inserts
        for name, value in scalars.items():
            self.board.add_scalar(name, value, step)
        eta = (self.total - step) / overall if overall > 0 else float("inf")
        score = f"{scalars['actor_mean_score']:.1f}" if scores else "-"
        self.log(
            f"learner: step {step:,}/{self.total:,} ({100 * step / self.total:.1f}%), "
            f"{rate:,.1f} updates/s, loss {metrics['loss']:.4f}, mean Q {metrics['q_mean']:.3f}, "
            f"lr {metrics['learning_rate']:.2e}, table {table.size:,} items, "
            f"env steps {table.inserts:,}, actors' mean score {score}, ETA {_duration(eta)}"
            + (f", {retries} calls retried while the server was away" if retries else "")
        )

    def close(self) -> None:
        self.board.close()


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{secs:02d}s"


def check_table(info, config: Config, address: str) -> None:
    """The server's table must be the config's: the stack the model reads, the same fields."""
    name = config.learner.table
    mine = next(t for t in config.tables if t.name == name).signature
    theirs = next((t for t in info.tables if t.name == name), None)
    if theirs is None:
        raise TableMismatch(
            f"the server at {address} has no table {name!r} (its tables: "
            f"{[t.name for t in info.tables]}): start it with the learner's config"
        )
    if (theirs.stack, theirs.stacked, dict(theirs.fields)) != (
        mine.stack,
        mine.stacked,
        mine.described(),
    ):
        raise TableMismatch(
            f"table {name!r} at {address} stacks {theirs.stack} steps of {theirs.stacked!r} with "
            f"fields {dict(theirs.fields)}; this learner's config has {mine.stack} of "
            f"{mine.stacked!r} (model.frames {config.model.frames}) with {mine.described()}: "
            "give the server and the learner the same --config"
        )


def train(
    address: str,
    config: Config,
    device: torch.device,
    run_dir: pathlib.Path,
    resume: bool,
    stop,
    timeout: float = 30.0,
    log=print,
    security=None,
) -> Learner:
    """Train against a replay server until ``train_steps`` or ``stop`` (an Event) is set;
    ``timeout`` for connecting and every unary call; ``security`` (a replay.client.Security):
    the token and TLS files to connect with. While the server is away (restarting, a cut link)
    every call is retried and the sample stream reopened, for up to
    ``learner.reconnect_timeout_s``; then a checkpoint, and ReplayError."""
    from flappy_dist.replay.client import ReplayClient, ReplayError, Retry

    cfg = config.learner
    learner = Learner(config, device)
    folder = run_dir / "checkpoints"
    path = newest_checkpoint(folder)
    if resume and path is None:
        log(f"learner: --resume, but no checkpoint in {folder}: starting afresh")
    elif resume:
        state = load_checkpoint(path)
        if state["model_config"] != dataclasses.asdict(config.model):
            raise RunDirInUse(
                f"{path} was trained with model {state['model_config']}, this config has "
                f"{dataclasses.asdict(config.model)}: resume with the run's own config "
                "(RUN_DIR/config.yaml after `flappy-dist run`), or use a fresh --run-dir"
            )
        if state["step"] >= cfg.train_steps:
            raise RunDirInUse(
                f"the run in {run_dir} finished at step {state['step']:,} (learner.train_steps "
                f"{cfg.train_steps:,}): raise it (--set learner.train_steps=N) to train on, or "
                "use a fresh --run-dir"
            )
        learner.load_state(state)
        log(f"learner: resumed from {path} at step {learner.step:,}")
    elif path is not None:  # its checkpoints would be mixed with, and pruned with, ours
        raise RunDirInUse(
            f"{folder} holds the checkpoints of an earlier run (the newest: {path.name}): give "
            "--resume to continue that run, or a fresh --run-dir"
        )
    with ReplayClient(address, timeout, security) as client:
        retry = Retry(address, cfg.reconnect_timeout_s, lambda line: log(f"learner: {line}"), stop)
        info = retry.call(client.server_info, what="ServerInfo")
        check_table(info, config, address)
        # Versions must rise past whatever the server holds (a learner started again).
        learner.version = max(learner.version, info.params.version)

        def publish(stopping: bool = False) -> None:
            learner.version += 1
            metadata = {"train_step": str(learner.step), "stop": "1" if stopping else "0"}
            blob = learner.published_weights()
            retry.call(client.set_params, blob, learner.version, metadata, what="publishing")

        def open_sampler():
            return open_learner_sampler(client, cfg, learner.device, SAMPLE_TIMEOUT_S)

        publish()
        progress = Progress(run_dir, cfg.train_steps, cfg.table, log)
        sampler = open_sampler()
        waited = 0.0
        try:
            while learner.step < cfg.train_steps and not stop.is_set():
                try:
                    batch = sampler.poll(POLL_S)
                except ReplayError as error:  # the stream broke: open another once back
                    sampler.close()
                    retry.failed(error, "sampling")
                    sampler = open_sampler()
                    continue
                if batch is None:
                    waited += POLL_S
                    if waited >= SAMPLE_TIMEOUT_S:
                        raise TimeoutError(
                            f"no batch from {address} for {SAMPLE_TIMEOUT_S:g} s: are actors "
                            "writing to it?"
                        )
                    continue
                waited = 0.0
                retry.succeeded()
                metrics = learner.train_step(batch)
                if learner.step % cfg.publish_every_updates == 0:
                    publish()
                if learner.step % cfg.checkpoint_every_updates == 0:
                    learner.save(folder)
                if learner.step % cfg.log_every_updates == 0 or learner.step == 1:
                    info = retry.call(client.server_info, what="ServerInfo")
                    progress.update(
                        learner.step, metrics, info, cfg.batch_size, learner.version, retry.retries
                    )
        except ReplayError:  # the server stayed away: keep what was learnt
            log(f"learner: checkpoint {learner.save(folder)} before giving up")
            raise
        finally:
            sampler.close()
            progress.close()
        done = learner.step >= cfg.train_steps
        path = learner.save(folder)  # first: the one thing a stop must not lose
        publish(stopping=done)
        log(
            f"learner: {'finished' if done else 'stopped'} at step {learner.step:,}; "
            f"checkpoint {path}"
        )
    return learner
