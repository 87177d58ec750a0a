"""Typed configuration read from YAML (configs/*.yaml); every bad value is named in the error.

A config has four sections, each optional but ``replay`` (defaults are the paper's Table 4):

    model:   {frames: 16, embed_dim: 128, num_heads: 6, ...}       ModelConfig
    actor:   {envs: 16, private_zone: 15, ...}                     ActorConfig
    learner: {batch_size: 256, learning_rate: 0.0003, ...}         LearnerConfig
    replay:
      tables:
        - name: experience
          max_size: 1000000
          sampler: uniform          # uniform, fifo, lifo, prioritized, max_heap, min_heap
          remover: fifo             # which item a full table deletes: the same six
          priority_exponent: 1.0    # a of prioritized: item i drawn with p_i^a / sum p^a
          max_times_sampled: 0      # delete an item once sampled this often; 0: never
          rate_limiter: {samples_per_insert: 32, min_size_to_sample: 1000, error_buffer: 3200}
          signature:
            stacked: obs            # the field each item stacks `stack` steps of (null: none)
            stack: 16               # (docs/replay.md: signatures of your own)
            # sequence: {length: 80, period: 40}   items of 80 steps, one every 40 (stacked: null)
            fields:
              obs: {dtype: float32, shape: [180]}
              action: {dtype: int64}
              reward: {dtype: float32}
              terminal: {dtype: bool}

``replay`` may also set the server's limits (``ServerLimits``): ``max_streams``,
``max_pending_insert_bytes`` and ``max_batch_size``.

A rate limiter with only ``min_size_to_sample`` is Reverb's MinSize. ``--set section.key=value``
on the command line overrides one value (parsed as YAML: ``--set learner.batch_size=64``; a
number indexes a list: ``--set replay.tables.0.max_size=50000``), and is checked like the file.
"""

import dataclasses
import pathlib
import typing

import numpy as np
import yaml

from flappy_dist.replay.chunk_codec import Field
from flappy_dist.replay.spec import (
    CODECS,
    STACKED,
    RateLimiterConfig,
    Sequence,
    ServerLimits,
    Signature,
    TableConfig,
    transition_problem,
)


class ConfigError(ValueError):
    """A config file that cannot be read, or a value in it that is not allowed."""


_HERE = pathlib.Path(__file__).resolve().parent
# configs/ as a wheel installs it (package data: flappy_dist/configs), else the repository's
CONFIGS = _HERE / "configs" if (_HERE / "configs").is_dir() else _HERE.parent / "configs"
DEFAULT = "cpu"  # every command's default --config: configs/cpu.yaml


def find(name) -> pathlib.Path:
    """A config by path, or by name (``cpu`` is configs/cpu.yaml), or by a path relative to
    the repository (``configs/cpu.yaml`` from any folder)."""
    path = pathlib.Path(name)
    if path.exists():
        return path
    # the package's configs/ (a wheel, a clone), then ./configs (a folder mounted there)
    for folder in (CONFIGS, pathlib.Path("configs")):
        for candidate in (folder / f"{name}.yaml", folder.parent / path):
            if not path.is_absolute() and candidate.exists():
                return candidate
    return path


def names() -> list[str]:
    """The configs that can be given by name."""
    return sorted(p.stem for p in CONFIGS.glob("*.yaml"))


def load_yaml(path) -> dict:
    path = find(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as error:
        raise ConfigError(
            f"cannot read config {path}: {error.strerror}; give a path, or a name of "
            f"{CONFIGS}: {', '.join(names())}"
        ) from None
    except yaml.YAMLError as error:
        raise ConfigError(f"config {path} is not valid YAML: {error}") from None
    if not isinstance(data, dict):
        raise ConfigError(
            f"config {path}: expected a mapping at the top, got {type(data).__name__}"
        )
    return data


def _mapping(value, where: str, keys: set[str], required: set[str]) -> dict:
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a mapping, got {value!r}")
    unknown = set(value) - keys
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(keys)}")
    missing = required - set(value)
    if missing:
        raise ConfigError(f"{where}: missing key(s) {sorted(missing)}")
    return value


def _int(value, where: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{where}: expected a whole number >= {minimum}, got {value!r}")
    return value


def _number(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    return float(value)


def _rate_limiter(value, where: str) -> RateLimiterConfig:
    keys = {"samples_per_insert", "min_size_to_sample", "error_buffer"}
    value = _mapping(value, where, keys, {"min_size_to_sample"})
    min_size = _int(value["min_size_to_sample"], f"{where}.min_size_to_sample", 1)
    if set(value) == {"min_size_to_sample"}:
        return RateLimiterConfig.min_size(min_size)
    if not {"samples_per_insert", "error_buffer"} <= set(value):
        raise ConfigError(f"{where}: give samples_per_insert and error_buffer together, or neither")
    try:
        return RateLimiterConfig.sample_to_insert_ratio(
            _number(value["samples_per_insert"], f"{where}.samples_per_insert"),
            min_size,
            _number(value["error_buffer"], f"{where}.error_buffer"),
        )
    except ValueError as error:
        raise ConfigError(f"{where}: {error}") from None


def _signature(value, where: str) -> Signature:
    value = _mapping(
        value, where, {"stacked", "stack", "horizon", "fields", "sequence"}, {"fields"}
    )
    fields = value["fields"]
    if not isinstance(fields, dict) or not fields:
        raise ConfigError(f"{where}.fields: expected a mapping of field names, got {fields!r}")
    parsed = []
    for name, spec in fields.items():
        at = f"{where}.fields.{name}"
        spec = _mapping(spec, at, {"dtype", "shape", "codec"}, {"dtype"})
        try:
            dtype = np.dtype(spec["dtype"])
        except TypeError:
            raise ConfigError(f"{at}.dtype: {spec['dtype']!r} is not a NumPy dtype") from None
        shape = spec.get("shape", [])
        if not isinstance(shape, list):
            raise ConfigError(f"{at}.shape: expected a list of sizes, got {shape!r}")
        codec = spec.get("codec", "auto")
        if codec not in CODECS:
            raise ConfigError(f"{at}.codec: {codec!r} is not one of {', '.join(CODECS)}")
        sizes = tuple(_int(d, f"{at}.shape", 1) for d in shape)
        parsed.append(Field(str(name), dtype, sizes, codec))
    sequence = None
    if "sequence" in value:  # items of `length` steps, one every `period`
        at = f"{where}.sequence"
        spec = _mapping(value["sequence"], at, {"length", "period"}, {"length", "period"})
        sequence = (
            _int(spec["length"], f"{at}.length", 1),
            _int(spec["period"], f"{at}.period", 1),
        )
    # null: no stacked field (a sequence table's default: it has none)
    stacked = value.get("stacked", None if sequence else STACKED)
    if stacked is not None and not isinstance(stacked, str):
        raise ConfigError(f"{where}.stacked: expected a field's name or null, got {stacked!r}")
    try:
        return Signature(
            tuple(parsed),
            stacked=stacked,
            stack=_int(value.get("stack", 16 if stacked else 1), f"{where}.stack", 1),
            horizon=_int(value.get("horizon", 1), f"{where}.horizon", 1),
            sequence=Sequence(*sequence) if sequence else None,
        )
    except ValueError as error:
        raise ConfigError(f"{where}: {error}") from None


def _table(value, where: str) -> TableConfig:
    keys = {
        "name",
        "max_size",
        "sampler",
        "remover",
        "max_times_sampled",
        "priority_exponent",
        "rate_limiter",
        "signature",
    }
    value = _mapping(value, where, keys, {"name", "max_size", "rate_limiter", "signature"})
    try:
        return TableConfig(
            name=str(value["name"]),
            max_size=_int(value["max_size"], f"{where}.max_size", 1),
            rate_limiter=_rate_limiter(value["rate_limiter"], f"{where}.rate_limiter"),
            signature=_signature(value["signature"], f"{where}.signature"),
            sampler=value.get("sampler", "uniform"),
            remover=value.get("remover", "fifo"),
            max_times_sampled=_int(
                value.get("max_times_sampled", 0), f"{where}.max_times_sampled", 0
            ),
            priority_exponent=_number(
                value.get("priority_exponent", 1.0), f"{where}.priority_exponent"
            ),
        )
    except ValueError as error:
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"{where}: {error}") from None


@dataclasses.dataclass(frozen=True)
class ReplayConfig:
    tables: tuple[TableConfig, ...]
    limits: ServerLimits


def replay_config(path, overrides: typing.Sequence[str] = ()) -> ReplayConfig:
    """The ``replay`` section of a config file (what a server reads), after ``--set``; the
    other sections present are checked too (a bad value is an error wherever it is)."""
    data = _data(path, overrides)
    if set(data) - {"replay"}:  # a whole config: every value and how they fit together
        _config(data, path)
    return ReplayConfig(tuple(_tables(data, path)), _limits(data, path))


REPLAY_KEYS = {"tables", *(f.name for f in dataclasses.fields(ServerLimits))}


def _limits(data: dict, path) -> ServerLimits:
    replay = data.get("replay")
    where = f"{path}: replay"
    limits = {k: v for k, v in replay.items() if k != "tables"} if isinstance(replay, dict) else {}
    return _dataclass_section(ServerLimits, limits, where, minimum=1)


def _tables(data: dict, path) -> list[TableConfig]:
    replay = _mapping(data.get("replay"), f"{path}: replay", REPLAY_KEYS, {"tables"})
    tables = replay["tables"]
    if not isinstance(tables, list) or not tables:
        raise ConfigError(f"{path}: replay.tables: expected a list of tables, got {tables!r}")
    parsed = [_table(t, f"{path}: replay.tables[{i}]") for i, t in enumerate(tables)]
    # The learner's tables look learner.n_step steps ahead (its items' horizon), whatever their
    # signature says (a config with no learner section, a server's, may set the horizon).
    learner = data.get("learner") if isinstance(data.get("learner"), dict) else {}
    n_step, name = learner.get("n_step"), learner.get("table", "experience")
    crashes = learner.get("crashes")
    horizon_of = {name, crashes.get("table") if isinstance(crashes, dict) else None}
    if isinstance(n_step, int) and not isinstance(n_step, bool) and n_step >= 1:
        for i, table in enumerate(parsed):
            if table.name in horizon_of:
                try:
                    signature = dataclasses.replace(table.signature, horizon=n_step)
                except ValueError as error:
                    raise ConfigError(f"{path}: learner.n_step: {error}") from None
                parsed[i] = dataclasses.replace(table, signature=signature)
    # With learner.prioritized, the learner's table samples by priority, with its exponent.
    prioritized = learner.get("prioritized")
    if isinstance(prioritized, dict):
        exponent = _prioritized(prioritized, f"{path}: learner.prioritized").priority_exponent
        parsed = [
            dataclasses.replace(t, sampler="prioritized", priority_exponent=exponent)
            if t.name == name
            else t
            for t in parsed
        ]
    names = [t.name for t in parsed]
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: replay.tables: table names must differ, got {names}")
    own = next((t for t in parsed if t.name == name), None)
    if crashes is not None and own is not None:  # learner.crashes of a table not declared
        wanted = _crashes(crashes, f"{path}: learner.crashes")
        if wanted.table not in names:
            # sampled from its first crash on: the learner waits for both tables, and the
            # learner's table's limiter holds the actors back meanwhile (a larger minimum
            # could wait for more crashes than the actors may play)
            limiter = RateLimiterConfig.min_size(wanted.steps)
            parsed.append(TableConfig(wanted.table, wanted.max_size, limiter, own.signature))
    return parsed


def _check_crashes(config: "Config", crashes: "CrashesConfig", names: list[str], path) -> None:
    """learner.crashes names a table of its own with the learner's table's signature, and
    its share of a batch is at least one item and leaves one for the learner's table."""
    where = f"{path}: learner.crashes"
    if crashes.table not in names or crashes.table == config.learner.table:
        raise ConfigError(
            f"{where}.table: {crashes.table!r} must be a table of replay.tables other than "
            f"the learner's {config.learner.table!r}; tables: {names}"
        )
    mine, theirs = (
        next(t for t in config.tables if t.name == n).signature
        for n in (config.learner.table, crashes.table)
    )
    if mine != theirs:
        raise ConfigError(
            f"{where}.table: table {crashes.table!r} must have the signature of "
            f"{config.learner.table!r} (the same items go into both; a YAML anchor shares it)"
        )
    rows = crash_rows(config.learner)
    if not 1 <= rows < config.learner.batch_size:
        raise ConfigError(
            f"{where}.share: {crashes.share:g} of a batch of {config.learner.batch_size} is "
            f"{rows} items; it must be at least 1 and leave at least 1 to the learner's table"
        )


def crash_rows(learner: "LearnerConfig") -> int:
    """The items of each batch drawn from the crash table (its last rows)."""
    if learner.crashes is None:
        return 0
    return round(learner.crashes.share * learner.batch_size)


PRIVATE_ZONES = (None, 0, 15, 30)
REDUCTIONS = ("avg", "max", "last")
EXPLORATIONS = ("decay", "ladder")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """The motion transformer (SPEC section 2)."""

    frames: int = 16  # T: frames of episodic memory the network sees, newest last
    embed_dim: int = 128
    num_heads: int = 6
    head_dim: int = 128  # dims per attention head (the paper's: not embed_dim / num_heads)
    num_layers: int = 2  # encoder blocks
    ff_mult: int = 4  # the MLP of a block is ff_mult * embed_dim wide
    reduction: str = "avg"  # how the T outputs become one: avg, max or last
    dropout: float = 0.0

    def __post_init__(self):
        _positive(self, "frames", "embed_dim", "num_heads", "head_dim", "num_layers", "ff_mult")
        _one_of("reduction", self.reduction, REDUCTIONS)
        _between("dropout", self.dropout, 0.0, 0.99)


@dataclasses.dataclass(frozen=True)
class ActorConfig:
    """One actor process: a vector env, Boltzmann exploration, a replay writer per env."""

    envs: int = 16  # games stepped together, inference batched over them
    private_zone: int | None = 15  # x of the paper's Equation (12); None: no penalty
    score_limit: int | None = None  # end (truncate) an episode at this many pipes; None: never
    warmup_steps: int = 1000  # env steps of random actions first (the paper: 1000 per actor)
    # How each env's Boltzmann temperature is set (agent/policy.py): "decay", one for all of an
    # actor's envs, temp_init x temp_decay per env step down to temp_min (the paper); "ladder",
    # every env of the fleet its own for the whole run, geometric from temp_init down to
    # temp_min, and the fleet's last ladder_greedy envs greedy.
    exploration: str = "decay"
    temp_init: float = 0.5  # Boltzmann temperature at the start (decay) or the hottest rung
    temp_min: float = 0.01  # the floor (decay) or the coldest rung that is not greedy
    temp_decay: float = 0.999999  # temperature factor per env step (decay)
    ladder_greedy: int = 1  # envs of the fleet that play greedily (ladder)
    param_pull_steps: int = 400  # env steps between checks for newer weights
    chunk_length: int = 64  # steps per chunk sent to the replay server
    # Give up (exit 1, naming the server) once the server has been away, or its rate limiter
    # has held a chunk back, this long (seconds); until then reconnect and resend.
    reconnect_timeout_s: float = 600.0
    table: str = "experience"

    def __post_init__(self):
        _positive(self, "envs", "param_pull_steps", "chunk_length", "reconnect_timeout_s")
        _one_of("private_zone", self.private_zone, PRIVATE_ZONES)
        _between("temp_decay", self.temp_decay, 0.0, 1.0)
        _one_of("exploration", self.exploration, EXPLORATIONS)
        if self.ladder_greedy < 0:
            raise ValueError(f"ladder_greedy must be >= 0, got {self.ladder_greedy}")
        if not 0 < self.temp_min <= self.temp_init:
            raise ValueError(f"temp_min must be > 0 and <= temp_init, got {self.temp_min}")
        if self.score_limit is not None and self.score_limit < 1:
            raise ValueError(f"score_limit must be >= 1 or null, got {self.score_limit}")


@dataclasses.dataclass(frozen=True)
class PrioritizedConfig:
    """Prioritized replay (arXiv 1511.05952): the learner's table draws item i with probability
    P(i) = p_i^a / sum p^a (a: ``priority_exponent``); after each update the item's
    |TD error| + ``epsilon`` goes back as its priority, and its loss is weighed by
    (N P(i))^-b / max (b: the importance exponent, from ``importance_start`` to
    ``importance_end`` over the budget)."""

    priority_exponent: float = 0.6
    importance_start: float = 0.4
    importance_end: float = 1.0
    epsilon: float = 1e-3

    def __post_init__(self):
        _between("priority_exponent", self.priority_exponent, 0.0, 10.0)
        _between("importance_exponent", self.importance_start, 0.0, 1.0)
        _between("importance_exponent", self.importance_end, 0.0, 1.0)
        if not self.epsilon > 0:
            raise ValueError(f"epsilon must be > 0, got {self.epsilon}")


@dataclasses.dataclass(frozen=True)
class CrashesConfig:
    """A second table of the steps before crashes, sampled at a fixed share of every batch
    (Reverb's multi-table pattern): each actor writes the last ``steps`` transitions before
    each crash into table ``table`` (their items; the frames before them go too, for the
    windows), and ``share`` of each batch is drawn from it, the rest from the learner's table.
    Its FIFO keeps the crashes of far more play than the learner's table holds. A table that
    replay.tables does not declare is made (``max_size`` items)."""

    table: str
    share: float = 0.125
    steps: int = 32
    # the table's size, where replay.tables does not declare it: then it is made with the
    # learner's table's signature and a MinSize limiter of one crash's items (``steps``)
    max_size: int = 20_000

    def __post_init__(self):
        if not 0.0 < self.share < 1.0:
            raise ValueError(f"share must be > 0 and < 1, got {self.share}")
        if self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")
        if self.max_size < 1:
            raise ValueError(f"max_size must be >= 1, got {self.max_size}")


@dataclasses.dataclass(frozen=True)
class LearnerConfig:
    """The train step of SPEC section 2 and how often the learner publishes and saves."""

    batch_size: int = 256
    # The budget: the learner stops at train_steps updates or after train_minutes of training,
    # whichever comes first (null: no such bound; one must be set). The learning rate's cosine
    # spans it whatever the machine's speed. `run --minutes M` sets train_minutes=M and
    # train_steps=null, `run --train-steps N` the other way round.
    train_steps: int | None = 1_000_000
    train_minutes: float | None = None
    learning_rate: float = 3e-4
    warmup_steps: int = 1000  # linear learning-rate warm-up, then cosine decay
    weight_decay: float = 1e-4  # AdamW; not on biases, LayerNorm or the position embedding
    global_clipnorm: float = 1.0
    gamma: float = 0.99
    # n-step returns: the target sums n discounted rewards, then bootstraps gamma^n max Q of the
    # state n steps on (1: the paper's 1-step target); the learner's table looks n steps ahead.
    n_step: int = 1
    # double DQN (arXiv 1509.06461): the online network picks the next action, the EMA network
    # values it (false: the EMA network's max, as the paper)
    double: bool = False
    # advantage learning (Bellemare et al. 2016, arXiv 1512.04860): the target less this share
    # of the EMA network's advantage of the action taken over its best one, which widens the
    # gap between the actions' values (0: the plain target)
    advantage_learning: float = 0.0
    # prioritized replay ({priority_exponent, importance_exponent: [start, end], epsilon}:
    # PrioritizedConfig); null: uniform
    prioritized: PrioritizedConfig | None = None
    # a table of the steps before crashes sampled at a fixed share ({table, share, steps}:
    # CrashesConfig); null: none
    crashes: CrashesConfig | None = None
    tau: float = 0.005  # EMA (target network) step after every update
    # From this share of the budget on (0 to 1), a uniform average of the EMA network's weights
    # after every update (stochastic weight averaging of the policy): checkpoints hold it, and
    # the final selection plays it as one more candidate for best.pt. null: none.
    average_from: float | None = None
    publish_every_updates: int = 100  # updates between publications of the EMA weights
    checkpoint_every_updates: int = 5000  # updates between checkpoints (and one at the end)
    # and one at least this often (seconds), the first 10 s after the first batch, so that a
    # killed learner loses little whatever its speed (null: by updates only)
    checkpoint_every_s: float | None = 60.0
    log_every_updates: int = 100  # updates between TensorBoard points and progress lines
    # batches fetched ahead of the train step (docs/replay.md, flow control)
    prefetch: int = 4
    threads: int = 1  # torch CPU threads for the train step
    seed: int | None = None  # seeds the networks' initialisation; None: drawn by torch
    device: str = "auto"  # where to train: auto (cuda if there is one), cpu or cuda
    bf16: bool = False  # the forward passes under bfloat16 autocast (for GPUs; weights stay fp32)
    compile: bool = False  # torch.compile the networks (for GPUs: minutes of compiling first)
    # Give up (checkpoint, exit 1, naming the server) once the server has been away this long
    # (seconds); until then retry with backoff and go on where it was.
    reconnect_timeout_s: float = 600.0
    table: str = "experience"

    def __post_init__(self):
        _positive(self, "batch_size", "publish_every_updates", "checkpoint_every_updates")
        if self.train_steps is None and self.train_minutes is None:
            raise ValueError("give a budget: train_steps or train_minutes (or both)")
        if self.train_steps is not None and self.train_steps < 1:
            raise ValueError(f"train_steps must be >= 1 or null, got {self.train_steps}")
        if self.train_minutes is not None and not self.train_minutes > 0:
            raise ValueError(f"train_minutes must be > 0 or null, got {self.train_minutes}")
        _positive(self, "reconnect_timeout_s")
        if self.checkpoint_every_s is not None:
            _positive(self, "checkpoint_every_s")
        _positive(self, "log_every_updates", "prefetch", "threads", "n_step")
        _one_of("device", self.device, ("auto", "cpu", "cuda"))
        _between("gamma", self.gamma, 0.0, 1.0)
        _between("learning_rate", self.learning_rate, 0.0, 1.0)
        _between("tau", self.tau, 0.0, 1.0)
        if not 0.0 <= self.advantage_learning < 1.0:
            raise ValueError(
                f"advantage_learning must be >= 0 and < 1, got {self.advantage_learning}"
            )
        if self.average_from is not None and not 0.0 <= self.average_from < 1.0:
            raise ValueError(
                f"average_from must be a share of the budget, >= 0 and < 1 (or null), got "
                f"{self.average_from}"
            )
        if self.train_steps is not None and self.warmup_steps >= self.train_steps:
            raise ValueError(
                f"warmup_steps ({self.warmup_steps}) must be < train_steps ({self.train_steps})"
            )


@dataclasses.dataclass(frozen=True)
class Config:
    model: ModelConfig
    actor: ActorConfig
    learner: LearnerConfig
    tables: tuple[TableConfig, ...]
    limits: ServerLimits


def _positive(config, *names) -> None:
    for name in names:
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(config, name)}")


def _one_of(name, value, allowed) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


def _between(name, value, low, high) -> None:
    if not low <= value <= high:
        raise ValueError(f"{name} must be in [{low}, {high}], got {value!r}")


def _dataclass_section(cls, value, where: str, minimum: int = 0):
    """``cls`` from a YAML mapping: unknown keys, wrong types and bad values named."""
    value = {} if value is None else value
    hints = typing.get_type_hints(cls)
    fields = {f.name: hints[f.name] for f in dataclasses.fields(cls)}
    value = _mapping(value, where, set(fields), set())
    kwargs = {}
    for key, given in value.items():
        kind = fields[key]
        optional = type(None) in typing.get_args(kind)
        base = next(t for t in (bool, int, float, str) if t is kind or t in typing.get_args(kind))
        if given is None and optional:
            kwargs[key] = None
        elif base is bool and isinstance(given, bool):
            kwargs[key] = given
        elif base is float and isinstance(given, (int, float)) and not isinstance(given, bool):
            kwargs[key] = float(given)
        elif base is int and isinstance(given, int) and not isinstance(given, bool):
            if given < minimum:
                raise ConfigError(
                    f"{where}.{key}: expected a whole number >= {minimum}, got {given!r}"
                )
            kwargs[key] = given
        elif base is str and isinstance(given, str):
            kwargs[key] = given
        else:
            allowed = f"{base.__name__}{' or null' if optional else ''}"
            raise ConfigError(f"{where}.{key}: expected {allowed}, got {given!r}")
    try:
        return cls(**kwargs)
    except ValueError as error:
        raise ConfigError(f"{where}: {error}") from None


def _override(data: dict, assignment: str) -> None:
    """Apply ``a.b.c=value`` (YAML value) to the config's data; a number indexes a list
    (``replay.tables.0.max_size=50000``). The result is validated afterwards, like the file."""
    key, sep, text = assignment.partition("=")
    path = key.split(".")
    if not sep or len(path) < 2 or not all(path):
        raise ConfigError(
            f"--set {assignment!r}: expected section.key=value, like learner.tau=0.01"
        )
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise ConfigError(f"--set {assignment!r}: the value is not valid YAML ({error})") from None
    node = data
    for depth, part in enumerate(path):
        last = depth == len(path) - 1
        where = ".".join(path[: depth + 1])
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ConfigError(
                    f"--set {assignment!r}: {where}: expected an index below {len(node)}"
                )
            part = int(part)
        elif not isinstance(node, dict):
            raise ConfigError(f"--set {assignment!r}: {'.'.join(path[:depth])} is not a mapping")
        if last:
            node[part] = value
        else:
            if isinstance(node, dict) and node.get(part) is None:
                node[part] = {}
            node = node[part]


SECTIONS = ("model", "actor", "learner", "replay")


def _data(path, overrides) -> dict:
    """The file's data with ``--set`` overrides applied, its sections checked."""
    data = load_yaml(path)
    for assignment in overrides:
        _override(data, assignment)
    unknown = set(data) - set(SECTIONS)
    if unknown:
        raise ConfigError(
            f"{path}: unknown section(s) {sorted(unknown)}; allowed: {', '.join(SECTIONS)}"
        )
    return data


def resolved_yaml(path, overrides: typing.Sequence[str] = ()) -> str:
    """The config file with its ``--set`` overrides applied and checked, as YAML: what a run
    directory keeps, so that the run can be repeated."""
    data = _data(path, overrides)
    _config(data, path)
    return f"# {find(path)} with --set {' '.join(overrides) or '(none)'}\n" + yaml.safe_dump(
        data, sort_keys=False
    )


def load(path, overrides: typing.Sequence[str] = ()) -> Config:
    """The whole config of a file, with ``section.key=value`` overrides applied."""
    return _config(_data(path, overrides), path)


def _prioritized(value, where: str) -> "PrioritizedConfig":
    keys = {"priority_exponent", "importance_exponent", "epsilon"}
    value = _mapping(value, where, keys, set())
    exponent = value.get("importance_exponent", [0.4, 1.0])
    if not isinstance(exponent, list):
        exponent = [exponent, exponent]
    if len(exponent) != 2:
        raise ConfigError(
            f"{where}.importance_exponent: expected a number or [start, end], got {exponent!r}"
        )
    try:
        return PrioritizedConfig(
            _number(value.get("priority_exponent", 0.6), f"{where}.priority_exponent"),
            *(_number(e, f"{where}.importance_exponent") for e in exponent),
            _number(value.get("epsilon", 1e-3), f"{where}.epsilon"),
        )
    except ValueError as error:
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"{where}: {error}") from None


def _crashes(value, where: str) -> CrashesConfig:
    value = _mapping(value, where, {"table", "share", "steps", "max_size"}, {"table"})
    if not isinstance(value["table"], str):
        raise ConfigError(f"{where}.table: expected a table's name, got {value['table']!r}")
    try:
        return CrashesConfig(
            value["table"],
            _number(value.get("share", 0.125), f"{where}.share"),
            _int(value.get("steps", 32), f"{where}.steps", 1),
            _int(value.get("max_size", 20_000), f"{where}.max_size", 1),
        )
    except ValueError as error:
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"{where}: {error}") from None


def _learner(value, where: str) -> "LearnerConfig":
    """The learner section; ``prioritized`` and ``crashes`` (mappings, or null) read apart."""
    if not isinstance(value, dict):
        return _dataclass_section(LearnerConfig, value, where)
    value = dict(value)
    apart = {}
    for key, parse in (("prioritized", _prioritized), ("crashes", _crashes)):
        if value.get(key) is not None:
            apart[key] = parse(value[key], f"{where}.{key}")
        value.pop(key, None)
    return dataclasses.replace(_dataclass_section(LearnerConfig, value, where), **apart)


def _config(data: dict, path) -> Config:
    config = Config(
        model=_dataclass_section(ModelConfig, data.get("model"), f"{path}: model"),
        actor=_dataclass_section(ActorConfig, data.get("actor"), f"{path}: actor"),
        learner=_learner(data.get("learner"), f"{path}: learner"),
        tables=tuple(_tables(data, path)),
        limits=_limits(data, path),
    )
    names = [t.name for t in config.tables]
    for role in ("actor", "learner"):
        table = getattr(config, role).table
        if table not in names:
            raise ConfigError(f"{path}: {role}.table: {table!r} is not a table; tables: {names}")
        problem = transition_problem(next(t for t in config.tables if t.name == table).signature)
        if problem:
            raise ConfigError(f"{path}: {role}.table {table!r}: {problem}")
    crashes = config.learner.crashes
    if crashes is not None:
        _check_crashes(config, crashes, names, path)
    stack = next(t for t in config.tables if t.name == config.learner.table).signature.stack
    if stack != config.model.frames:
        raise ConfigError(
            f"{path}: model.frames ({config.model.frames}) must equal the stack of table "
            f"{config.learner.table!r} ({stack})"
        )
    return config
