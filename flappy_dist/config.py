"""Typed configuration read from YAML (configs/*.yaml); every bad value is named in the error.

Only the replay server's section exists so far:

    replay:
      tables:
        - name: experience
          max_size: 1000000
          sampler: uniform          # the only sampler
          remover: fifo             # the only remover
          max_times_sampled: 0      # delete an item once sampled this often; 0: never
          rate_limiter: {samples_per_insert: 32, min_size_to_sample: 1000, error_buffer: 3200}
          signature:
            stacked: obs            # the field each item stacks `stack` steps of
            stack: 16
            fields:
              obs: {dtype: float32, shape: [180]}
              action: {dtype: int64}
              reward: {dtype: float32}
              terminal: {dtype: bool}

A rate limiter with only ``min_size_to_sample`` is Reverb's MinSize.
"""

import pathlib

import numpy as np
import yaml

from flappy_dist.replay.chunk_codec import Field
from flappy_dist.replay.rate_limiter import RateLimiterConfig
from flappy_dist.replay.table import Signature, TableConfig


class ConfigError(ValueError):
    """A config file that cannot be read, or a value in it that is not allowed."""


def load_yaml(path) -> dict:
    path = pathlib.Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as error:
        raise ConfigError(f"cannot read config {path}: {error.strerror}") from None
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
    value = _mapping(value, where, {"stacked", "stack", "fields"}, {"fields"})
    fields = value["fields"]
    if not isinstance(fields, dict) or not fields:
        raise ConfigError(f"{where}.fields: expected a mapping of field names, got {fields!r}")
    parsed = []
    for name, spec in fields.items():
        at = f"{where}.fields.{name}"
        spec = _mapping(spec, at, {"dtype", "shape"}, {"dtype"})
        try:
            dtype = np.dtype(spec["dtype"])
        except TypeError:
            raise ConfigError(f"{at}.dtype: {spec['dtype']!r} is not a NumPy dtype") from None
        shape = spec.get("shape", [])
        if not isinstance(shape, list):
            raise ConfigError(f"{at}.shape: expected a list of sizes, got {shape!r}")
        parsed.append(Field(str(name), dtype, tuple(_int(d, f"{at}.shape", 1) for d in shape)))
    try:
        return Signature(
            tuple(parsed),
            stacked=value.get("stacked", "obs"),
            stack=_int(value.get("stack", 16), f"{where}.stack", 1),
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
        )
    except ValueError as error:
        if isinstance(error, ConfigError):
            raise
        raise ConfigError(f"{where}: {error}") from None


def replay_tables(path) -> list[TableConfig]:
    """The tables of the ``replay`` section of a config file."""
    data = load_yaml(path)
    replay = _mapping(data.get("replay"), f"{path}: replay", {"tables"}, {"tables"})
    tables = replay["tables"]
    if not isinstance(tables, list) or not tables:
        raise ConfigError(f"{path}: replay.tables: expected a list of tables, got {tables!r}")
    parsed = [_table(t, f"{path}: replay.tables[{i}]") for i, t in enumerate(tables)]
    names = [t.name for t in parsed]
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: replay.tables: table names must differ, got {names}")
    return parsed
