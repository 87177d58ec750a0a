"""Prometheus metrics of a replay server (``flappy-dist server --metrics-port N``): the numbers
of ServerInfo, read afresh at every scrape."""

from prometheus_client import CollectorRegistry, start_http_server
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

PREFIX = "flappy_dist_"


class ServerCollector:
    """Turns a ServerInfoResponse (from ``info()``) into metric families."""

    def __init__(self, info):
        self._info = info

    def collect(self):
        info = self._info()

        def family(kind, name, doc, labels=()):
            cls = CounterMetricFamily if kind == "counter" else GaugeMetricFamily
            return cls(PREFIX + name, doc, labels=list(labels))

        tables = {
            "table_size": ("gauge", "items in the table", "size"),
            "table_max_size": ("gauge", "the table's max_size", "max_size"),
            "table_inserts": ("counter", "items inserted since the table began", "inserts"),
            "table_samples": ("counter", "items sampled (a batch of 256 counts 256)", "samples"),
            "table_deletes": (
                "counter",
                "items deleted (by the remover, max_times_sampled or key)",
                "deletes",
            ),
            "table_stored_bytes": ("gauge", "coded bytes of the chunks held", "stored_bytes"),
            "table_codebook_values": (
                "gauge",
                "distinct values in the stacked field's codebook (at most 65,535)",
                "codebook_values",
            ),
            "table_escaped_values": (
                "counter",
                "values stored raw since the codebook filled",
                "escaped_values",
            ),
            "table_episodes": ("gauge", "episodes with chunks in the table", "episodes"),
            "table_duplicate_chunks": (
                "counter",
                "resent chunks the table had already",
                "duplicate_chunks",
            ),
            "table_episodes_lost": (
                "counter",
                "chunks of episodes the table could not continue",
                "episodes_lost",
            ),
            "table_priority_min": ("gauge", "the smallest priority of an item", "priority_min"),
            "table_priority_mean": ("gauge", "the items' mean priority", "priority_mean"),
            "table_priority_max": ("gauge", "the largest priority of an item", "priority_max"),
            "table_priority_updates": (
                "counter",
                "priorities set by MutatePriorities",
                "priority_updates",
            ),
            "table_unknown_keys": (
                "counter",
                "MutatePriorities keys the table did not hold",
                "unknown_keys",
            ),
        }
        for name, (kind, doc, key) in tables.items():
            metric = family(kind, name, doc, ["table"])
            for t in info.tables:
                metric.add_metric([t.name], getattr(t, key))
            yield metric
        blocked = family(
            "counter",
            "limiter_blocked_seconds",
            "time calls waited for the rate limiter",
            ["table", "side"],
        )
        waiting = family("gauge", "limiter_waiting", "calls waiting for it now", ["table", "side"])
        for t in info.tables:
            blocked.add_metric([t.name, "insert"], t.blocked_insert_seconds)
            blocked.add_metric([t.name, "sample"], t.blocked_sample_seconds)
            waiting.add_metric([t.name, "insert"], t.waiting_inserts)
            waiting.add_metric([t.name, "sample"], t.waiting_samples)
        yield blocked
        yield waiting
        streams = family("gauge", "streams", "open streams: writers and samplers", ["kind"])
        streams.add_metric(["insert"], info.writers)
        streams.add_metric(["sample"], info.samplers)
        yield streams
        refused = family("counter", "refused", "calls refused at a server limit", ["limit"])
        refused.add_metric(["max_streams"], info.limits.refused_streams)
        refused.add_metric(["max_pending_insert_bytes"], info.limits.refused_inserts)
        yield refused
        rate = family("gauge", "actor_env_steps_per_second", "each actor's env steps/s", ["actor"])
        for a in info.actors:
            rate.add_metric([a.name], a.env_steps_per_second)
        yield rate
        scalars = [
            ("gauge", "pending_insert_bytes", "insert requests not yet in a table",
             info.limits.pending_insert_bytes),
            ("gauge", "actors", "actors that reported in the last minute", info.episodes.actors),
            ("gauge", "episodes_awaiting_writer", "open episodes whose stream broke",
             info.limits.episodes_awaiting_writer),
            ("counter", "episodes_abandoned", "episodes ended when their writer did not return",
             info.limits.episodes_abandoned),
            ("counter", "episodes_reported", "episodes the actors reported",
             info.episodes.reported),
            ("gauge", "params_version", "version of the newest parameters", info.params.version),
            ("gauge", "params_bytes", "size of the newest parameters", info.params.size_bytes),
            ("gauge", "uptime_seconds", "since the server started", info.uptime_seconds),
            ("counter", "checkpoints_written", "checkpoints written since the start",
             info.checkpoints.written),
            ("counter", "checkpoints_failed", "checkpoints that failed (a full disk)",
             info.checkpoints.failed),
            ("gauge", "checkpoint_free_bytes", "free space on the checkpoint folder's disk",
             info.checkpoints.free_bytes),
        ]  # fmt: skip
        for kind, name, doc, value in scalars:
            metric = family(kind, name, doc)
            metric.add_metric([], value)
            yield metric


def serve_metrics(info, host: str, port: int):
    """Serve /metrics on host:port from a thread; returns the HTTP server (``shutdown()``)."""
    registry = CollectorRegistry()
    registry.register(ServerCollector(info))
    server, _thread = start_http_server(port, addr=host, registry=registry)
    return server
