"""The learner: trains the motion transformer on sampled batches, publishes its EMA weights.

The train step (SPEC section 2): Q(s, a) of the online network against the n-step target
sum_k gamma^k r_{t+k} + gamma^n max_a' Q_ema(s_{t+n}, a'), which stops at the first terminal
step (``n_step`` 1: the paper's r + gamma (1 - terminal) max_a' Q_ema(s', a')); with ``double``
the online network picks a' and the EMA network values it. LogCosh loss, AdamW (no weight
decay on biases, LayerNorm or the position embedding), global gradient-norm clip, linear
warm-up then cosine decay to 0 at the end of the budget (``train_steps`` updates or
``train_minutes`` of training, whichever comes first); after every step the EMA network moves
``tau`` towards the online one. The EMA network is what actors play with: it is published
every ``publish_every_updates``, with metadata ``train_step`` and, once the budget is spent,
``stop=1``.

A checkpoint holds both networks, the optimizer, the step, the training time so far and
torch's RNG state, so ``--resume`` continues exactly where the run stopped (a time budget
goes on from the time trained so far). SIGTERM/SIGINT end the run after the current update
with a checkpoint (actors are not told to stop: a resumed learner finds them still playing).
"""

import copy
import dataclasses
import math
import os
import pathlib
import time

import torch
from torch.nn import functional as F

from flappy_dist import published
from flappy_dist.agent.model import MotionTransformer
from flappy_dist.agent.weights import model_record, to_bytes
from flappy_dist.config import Config, crash_rows

CHECKPOINT_GLOB = "learner-*.pt"


class RunDirInUse(RuntimeError):
    """A new run was pointed at the run directory of another."""


class TableMismatch(RuntimeError):
    """The server's table does not hold what the learner's config trains on."""


KEEP_CHECKPOINTS = 3
FIRST_CHECKPOINT_S = 10.0  # the first checkpoint by time (learner.checkpoint_every_s)
SAMPLE_TIMEOUT_S = 600.0  # the rate limiter may hold sampling back this long (actors warming up)
POLL_S = 0.5  # how often a waiting learner looks at its stop flag


def log_cosh(x: torch.Tensor) -> torch.Tensor:
    """log(cosh(x)), without overflow for large |x|."""
    return x + F.softplus(-2.0 * x) - math.log(2.0)


def learning_rate_factor(step: int, warmup: int, progress: float) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``progress`` 1 (how far
    through the budget the run is, after its warm-up)."""
    if step < warmup:
        return (step + 1) / warmup
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def n_step_target(
    reward: torch.Tensor, terminal: torch.Tensor, next_q: torch.Tensor, gamma: float
) -> torch.Tensor:
    """sum_k gamma^k r_k over the steps up to and including the first terminal one, plus
    gamma^n next_q if none of the n steps was terminal. ``reward``, ``terminal``: (B, n), or
    (B,) for n = 1; ``next_q``: (B,), the value of the state n steps on."""
    if reward.dim() == 1:
        reward, terminal = reward[:, None], terminal[:, None]
    n = reward.shape[1]
    alive = torch.cumprod(1.0 - terminal, dim=1)  # no terminal among steps 0..k
    returns = reward[:, 0]
    for k in range(1, n):  # the steps after a terminal one count nothing
        returns = returns + gamma**k * alive[:, k - 1] * reward[:, k]
    return returns + gamma**n * alive[:, -1] * next_q


def importance_weights(probability, table_size, exponent: float) -> torch.Tensor:
    """(N P(i))^-b of each drawn item, over the batch's largest (so weights are <= 1)."""
    probability = torch.as_tensor(probability, dtype=torch.float64)
    size = torch.as_tensor(table_size, dtype=torch.float64)
    weights = (size * probability) ** -exponent
    return (weights / weights.max()).float()


def open_learner_sampler(client, cfg, device: torch.device, timeout: float):
    """The learner's batches (with learner.crashes, its share of each from the crash table):
    on the CPU from a sampler process (a sampler thread would slow the train step), on a GPU
    from a thread that decodes on the device."""
    from flappy_dist.replay.process_sampler import ProcessSampler
    from flappy_dist.replay.sampler import open_sampler

    crashes = crash_rows(cfg)  # learner.crashes: the last rows of each batch from its table
    first, also = (cfg.table, cfg.batch_size - crashes), []
    if crashes:
        also.append((cfg.crashes.table, crashes))
    if device.type == "cpu":
        return ProcessSampler(client, *first, cfg.prefetch, timeout, also)
    return open_sampler(client, [first, *also], cfg.prefetch, timeout, device)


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
            fused=True,  # one kernel for the whole update: 3x faster than foreach on the CPU
        )
        # the tensors the EMA update reads and writes (loading a state copies into them)
        self._ema_parameters = list(self.ema.parameters())
        self._online_parameters = list(self.model.parameters())
        self.step = 0
        self.trained_s = 0.0  # time spent training (the clock of a train_minutes budget)
        self.version = 0  # of the last weights published
        self.new_priorities: torch.Tensor | None = None  # |TD error| + epsilon of the last batch
        # the mean of the EMA network's weights after each update from learner.average_from on
        self.average: MotionTransformer | None = None
        self.averaged = 0  # updates in it

    def progress(self, warmup: int = 0) -> float:
        return progress(self.config.learner, self.step, self.trained_s, warmup)

    def done(self) -> bool:
        return self.progress() >= 1.0

    def learning_rate(self) -> float:
        """The rate of the next update: warm-up, then a cosine over the rest of the budget."""
        cfg = self.config.learner
        factor = learning_rate_factor(self.step, cfg.warmup_steps, self.progress(cfg.warmup_steps))
        return cfg.learning_rate * factor

    def train_step(self, batch: dict) -> dict[str, float]:
        cfg = self.config.learner
        to = self.device
        obs = torch.as_tensor(batch["obs"], device=to)
        next_obs = torch.as_tensor(batch["next_obs"], device=to)
        action = torch.as_tensor(batch["action"], device=to).long()
        reward = torch.as_tensor(batch["reward"], device=to).float()
        terminal = torch.as_tensor(batch["terminal"], device=to).float()
        if action.dim() > 1:  # an n-step batch: the action of its first step
            action = action[:, 0]
        self.model.train()
        with torch.autocast(to.type, torch.bfloat16, enabled=cfg.bf16):
            values = self.online(obs).float()
            q = values.gather(1, action[:, None])[:, 0]
            with torch.no_grad():
                next_values = self.target(next_obs).float()
                if cfg.double:  # the online network's choice, the EMA network's value of it
                    choice = self.online(next_obs).argmax(dim=1, keepdim=True)
                    next_q = next_values.gather(1, choice)[:, 0]
                else:
                    next_q = next_values.amax(dim=1)
                if cfg.advantage_learning:
                    ema_values = self.target(obs).float()
                    shortfall = ema_values.amax(dim=1) - ema_values.gather(1, action[:, None])[:, 0]
        target = n_step_target(reward, terminal, next_q, cfg.gamma)
        if cfg.advantage_learning:
            target = target - cfg.advantage_learning * shortfall
        errors = target - q
        # items whose n steps end in a crash: how often the learner sees one, and its values
        crashing = (terminal.amax(dim=1) if terminal.dim() > 1 else terminal) > 0
        metrics = {
            # |Q(flap) - Q(no flap)|: how firmly the online network tells the actions apart
            "action_gap": (values[:, 1] - values[:, 0]).detach().abs().mean().item(),
            "target_mean": target.mean().item(),
            "td_error": errors.detach().abs().mean().item(),
            "crash_share": crashing.float().mean().item(),
        }
        if crashing.any():
            metrics["q_before_crash"] = q.detach()[crashing].mean().item()
        rows = len(q) - crash_rows(cfg)  # the learner's table's (the rest: the crash table's)
        if cfg.prioritized is None:
            loss = log_cosh(errors).mean()
            metrics["table_crash_share"] = crashing[:rows].float().mean().item()
        else:  # importance weights undo the prioritized draw's bias
            exponent = self.importance_exponent()
            weights = importance_weights(batch["probability"], batch["table_size"], exponent)
            loss = (weights.to(to) * log_cosh(errors)).mean()
            self.new_priorities = errors.detach().abs().cpu() + cfg.prioritized.epsilon
            metrics["importance_exponent"] = exponent
            # the table's share, each drawn item weighted by 1 / its probability
            inverse = 1.0 / torch.as_tensor(batch["probability"][:rows], dtype=torch.float64)
            share = (inverse * crashing[:rows].cpu()).sum() / inverse.sum()
            metrics["table_crash_share"] = share.item()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(
            self.model.parameters(), cfg.global_clipnorm, foreach=True
        )
        rate = self.learning_rate()
        for group in self.optimizer.param_groups:
            group["lr"] = rate
        self.optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._ema_parameters, self._online_parameters, cfg.tau)
        self.step += 1
        if cfg.average_from is not None and self.progress() >= cfg.average_from:
            self._add_to_average()
        return {
            "loss": loss.item(),
            "q_mean": q.mean().item(),
            "grad_norm": grad_norm.item(),
            "learning_rate": rate,
            **metrics,
        }

    def _add_to_average(self) -> None:
        if self.average is None:
            self.average = copy.deepcopy(self.ema)
        else:
            with torch.no_grad():
                torch._foreach_lerp_(
                    list(self.average.parameters()), self._ema_parameters, 1.0 / (self.averaged + 1)
                )
        self.averaged += 1

    def importance_exponent(self) -> float:
        """b of the importance weights now: from start to end over the budget."""
        p = self.config.learner.prioritized
        return p.importance_start + (p.importance_end - p.importance_start) * min(
            1.0, self.progress()
        )

    def published_weights(self) -> bytes:
        return to_bytes(self.ema)

    def state(self) -> dict:
        return {
            **model_record(self.ema),  # "policy": what eval and the actors play with
            "online": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "trained_s": self.trained_s,
            "version": self.version,
            "torch_rng": torch.get_rng_state(),
            "config": dataclasses.asdict(self.config.learner),
            **(
                {}
                if self.average is None
                else {"average": self.average.state_dict(), "averaged": self.averaged}
            ),
        }

    def load_state(self, state: dict) -> None:
        self.ema.load_state_dict(state["policy"])
        self.model.load_state_dict(state["online"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.step, self.version = state["step"], state["version"]
        self.trained_s = state.get("trained_s", 0.0)  # checkpoints before time budgets: none
        torch.set_rng_state(state["torch_rng"])
        if "average" in state:
            self.average = copy.deepcopy(self.ema)
            self.average.load_state_dict(state["average"])
            self.averaged = state["averaged"]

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


def progress(cfg, step: int, trained_s: float, warmup: int = 0) -> float:
    """How far through the budget of ``cfg`` (learner:) a run is, 1 when done: the larger of
    the share of train_steps done (counted from step ``warmup``) and of train_minutes."""
    shares = []
    if cfg.train_steps is not None:
        shares.append((step - warmup) / (cfg.train_steps - warmup))
    if cfg.train_minutes is not None:
        shares.append(trained_s / (60.0 * cfg.train_minutes))
    return max(shares)


def finished_checkpoint(config: Config, run_dir: pathlib.Path) -> pathlib.Path | None:
    """The newest checkpoint of the run in ``run_dir`` if it has spent the budget of
    ``config``; None if it has not, or there is none."""
    path = newest_checkpoint(run_dir / "checkpoints")
    if path is None:
        return None
    state = load_checkpoint(path)
    spent = progress(config.learner, state["step"], state.get("trained_s", 0.0))
    return path if spent >= 1.0 else None


def budget_text(config) -> str:
    """The learner's budget in words: '200,000 updates', '20 minutes' or both."""
    parts = []
    if config.train_steps is not None:
        parts.append(f"{config.train_steps:,} updates")
    if config.train_minutes is not None:
        parts.append(f"{config.train_minutes:g} minutes")
    return " or ".join(parts)


class Means:
    """Each train-step metric's mean over the updates since the last ``take`` (a metric
    that some updates lack, such as ``q_before_crash``, over those that have it)."""

    def __init__(self):
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}

    def add(self, metrics: dict[str, float]) -> None:
        for name, value in metrics.items():
            self.sums[name] = self.sums.get(name, 0.0) + value
            self.counts[name] = self.counts.get(name, 0) + 1

    def take(self) -> dict[str, float]:
        means = {name: total / self.counts[name] for name, total in self.sums.items()}
        self.sums, self.counts = {}, {}
        return means


class Progress:
    """Console line and TensorBoard scalars every ``log_every_updates``: the train step's
    metrics as means over the updates since the last line."""

    def __init__(self, run_dir: pathlib.Path, budget: str, table: str, log):
        from torch.utils.tensorboard import SummaryWriter

        self.board = SummaryWriter(str(run_dir / "tensorboard"))
        self.budget, self.table, self.log = budget, table, log
        self.start_time, self.start_step, self.start_progress = time.monotonic(), None, 0.0
        self.last_time, self.last_step, self.last_reported = time.monotonic(), 0, 0

    def update(
        self,
        step: int,
        progress: float,
        metrics: dict,
        info,
        batch_size: int,
        version: int,
        retries: int = 0,
    ) -> None:
        now = time.monotonic()
        if self.start_step is None:
            self.start_time, self.start_step, self.start_progress = now, step, progress
            self.last_time, self.last_step = now, step
            return
        rate = (step - self.last_step) / max(now - self.last_time, 1e-9)
        # budget done per second since this process began
        overall = (progress - self.start_progress) / max(now - self.start_time, 1e-9)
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
        eta = (1.0 - progress) / overall if overall > 0 else float("inf")
        score = f"{scalars['actor_mean_score']:.1f}" if scores else "-"
        self.log(
            f"learner: step {step:,} ({100 * progress:.1f}% of {self.budget}), "
            f"{rate:,.1f} updates/s, loss {metrics['loss']:.4f}, mean Q {metrics['q_mean']:.3f}, "
            f"lr {metrics['learning_rate']:.2e}, items before a crash "
            f"{100 * metrics['crash_share']:.2f}% of sampled "
            f"(~{100 * metrics['table_crash_share']:.2f}% of the table), "
            f"table {table.size:,} items, "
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
    horizon = theirs.horizon or 1  # 0 from servers that predate n-step tables
    if _signature_of(theirs) != (mine.stack, mine.horizon, mine.stacked, mine.described()):
        raise TableMismatch(
            f"table {name!r} at {address} stacks {theirs.stack} steps of {theirs.stacked!r}, "
            f"{horizon} ahead, with fields {dict(theirs.fields)}; this learner's config has "
            f"{mine.stack} of {mine.stacked!r} (model.frames {config.model.frames}), "
            f"{mine.horizon} ahead (learner.n_step), with {mine.described()}: give the server "
            "and the learner the same --config"
        )

    crashes = config.learner.crashes
    if crashes is not None:
        found = next((t for t in info.tables if t.name == crashes.table), None)
        if found is None or _signature_of(found) != _signature_of(theirs):
            raise TableMismatch(
                f"learner.crashes: the server at {address} has "
                + ("no table" if found is None else "a table of another signature as")
                + f" {crashes.table!r} (its tables: {[t.name for t in info.tables]}): start "
                "it with the learner's config"
            )

    if config.learner.prioritized is not None and theirs.sampler != "prioritized":
        raise TableMismatch(
            f"learner.prioritized needs table {name!r} to sample by priority; at {address} it "
            f"samples {theirs.sampler or 'uniform'}: give the server and the learner the same "
            "--config"
        )


def _signature_of(table) -> tuple:
    """What a server's TableInfo says of its items: the stack, horizon, stacked field, fields."""
    return (table.stack, table.horizon or 1, table.stacked, dict(table.fields))


def resumed_learner(config: Config, device, run_dir: pathlib.Path, resume: bool, log) -> Learner:
    """A new Learner, or with ``resume`` the run's newest checkpoint's; RunDirInUse for a run
    folder that holds another run's checkpoints, another model's, or a finished run."""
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
        learner.load_state(state)
        if learner.done():
            raise RunDirInUse(
                f"the run in {run_dir} finished at step {state['step']:,} after "
                f"{learner.trained_s / 60:.1f} minutes of training (its budget: "
                f"{budget_text(config.learner)}): raise learner.train_steps or "
                "learner.train_minutes (--set learner.train_steps=N) to train on, or use a "
                "fresh --run-dir"
            )
        log(f"learner: resumed from {path} at step {learner.step:,}")
    elif path is not None:  # its checkpoints would be mixed with, and pruned with, ours
        raise RunDirInUse(
            f"{folder} holds the checkpoints of an earlier run (the newest: {path.name}): give "
            "--resume to continue that run, or a fresh --run-dir"
        )
    return learner


class Batches:
    """The learner's sample stream, opened again when it breaks while the server is away (for
    up to learner.reconnect_timeout_s, ``retry``'s); TimeoutError when no batch came for
    SAMPLE_TIMEOUT_S."""

    def __init__(self, client, cfg, device: torch.device, retry):
        self.client, self.cfg, self.device, self.retry = client, cfg, device, retry
        self.sampler = open_learner_sampler(client, cfg, device, SAMPLE_TIMEOUT_S)
        self.waited = 0.0

    def poll(self) -> dict | None:
        """The next batch, or None after POLL_S without one."""
        from flappy_dist.replay.protocol import ReplayError

        try:
            batch = self.sampler.poll(POLL_S)
        except ReplayError as error:  # the stream broke: open another once the server is back
            self.sampler.close()
            self.retry.failed(error, "sampling")
            self.sampler = open_learner_sampler(
                self.client, self.cfg, self.device, SAMPLE_TIMEOUT_S
            )
            return None
        if batch is None:
            self.waited += POLL_S
            if self.waited >= SAMPLE_TIMEOUT_S:
                raise TimeoutError(
                    f"no batch from {self.client.address} for {SAMPLE_TIMEOUT_S:g} s: are "
                    "actors writing to it?"
                )
            return None
        self.waited = 0.0
        self.retry.succeeded()
        return batch

    def prioritize(self, batch: dict, priorities: torch.Tensor) -> None:
        """Send the items' new priorities back, without waiting (the sampler's thread or
        process does)."""
        self.sampler.update_priorities(batch["key"], priorities)

    def close(self) -> None:
        self.sampler.close()


class TrainingClock:
    """The training time, counted into ``learner.trained_s`` from the first batch on (a budget
    in minutes spans it), and when a checkpoint is due by time (learner.checkpoint_every_s:
    FIRST_CHECKPOINT_S after the first batch, then every so often)."""

    def __init__(self, learner: Learner):
        self.learner, self.every_s = learner, learner.config.learner.checkpoint_every_s
        self.now: float | None = None
        self.save_at = math.inf

    def tick(self) -> None:
        if self.now is not None:
            now = time.monotonic()
            self.learner.trained_s += now - self.now
            self.now = now

    def batch_came(self) -> None:
        if self.now is None:
            self.now = time.monotonic()
            if self.every_s is not None:
                self.save_at = self.now + min(FIRST_CHECKPOINT_S, self.every_s)

    def save_due(self) -> bool:
        return self.now >= self.save_at

    def saved(self) -> None:
        if self.every_s is not None:
            self.save_at = self.now + self.every_s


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
    from flappy_dist.replay.client import ReplayClient, Retry
    from flappy_dist.replay.protocol import ReplayError

    cfg, folder = config.learner, run_dir / "checkpoints"
    learner = resumed_learner(config, device, run_dir, resume, log)
    with ReplayClient(address, timeout, security) as client:
        retry = Retry(address, cfg.reconnect_timeout_s, lambda line: log(f"learner: {line}"), stop)
        info = retry.call(client.server_info, what="ServerInfo")
        check_table(info, config, address)
        # Versions must rise past whatever the server holds (a learner started again).
        learner.version = max(learner.version, info.params.version)

        def publish(stop: bool = False) -> None:
            learner.version += 1
            weights = (learner.published_weights(), learner.version, learner.step, stop)
            retry.call(published.publish, client, *weights, what="publishing")

        publish()
        progress = Progress(run_dir, budget_text(cfg), cfg.table, log)
        batches, clock = Batches(client, cfg, learner.device, retry), TrainingClock(learner)
        means = Means()
        try:
            while not learner.done() and not stop.is_set():
                clock.tick()
                batch = batches.poll()
                if batch is None:
                    continue
                clock.batch_came()
                means.add(learner.train_step(batch))
                step = learner.step
                if cfg.prioritized is not None:
                    batches.prioritize(batch, learner.new_priorities)
                if step % cfg.publish_every_updates == 0:
                    publish()
                if step % cfg.checkpoint_every_updates == 0 or clock.save_due():
                    learner.save(folder)
                    clock.saved()
                if step % cfg.log_every_updates == 0 or step == 1:
                    info = retry.call(client.server_info, what="ServerInfo")
                    shown = (learner.progress(), means.take(), info, cfg.batch_size)
                    progress.update(step, *shown, learner.version, retry.retries)
        except ReplayError:  # the server stayed away: keep what was learnt
            log(f"learner: checkpoint {learner.save(folder)} before giving up")
            raise
        finally:
            batches.close()
            progress.close()
        done = learner.done()
        path = learner.save(folder)  # first: the one thing a stop must not lose
        publish(stop=done)
        log(
            f"learner: {'finished' if done else 'stopped'} at step {learner.step:,} after "
            f"{learner.trained_s / 60:.1f} minutes of training; checkpoint {path}"
        )
    return learner
