"""``flappy-dist stats``: a replay server's ServerInfo, as a table a person reads or as JSON."""

import json
import math
import sys
import threading
import time


def info_dict(message) -> dict:
    """A message as plain Python values, every field present."""
    out = {}
    for field in message.DESCRIPTOR.fields:
        value = getattr(message, field.name)
        if field.message_type is not None and field.message_type.GetOptions().map_entry:
            held = field.message_type.fields_by_name["value"].message_type
            value = {k: info_dict(v) if held else v for k, v in value.items()}
        elif field.message_type is not None:
            value = [info_dict(v) for v in value] if field.is_repeated else info_dict(value)
        elif field.is_repeated:
            value = list(value)
        out[field.name] = value
    return out


def _json_safe(value):
    """JSON has no infinities (MinSize limiters have infinite bounds): those become null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_json_safe(v) for v in value]
    return value


SILENT_S = 10.0  # an actor that has not reported for this long is shown as silent
MAX_RUNGS_SHOWN = 64  # exploration rungs listed one per line
NO_BOUND = sys.maxsize  # what insertable_now / sampleable_now say when nothing limits them


def _count(n: int) -> str:
    return "no bound" if n >= NO_BOUND else f"{n:,}"


def format_fleet(actors: list[dict]) -> list[str]:
    if not actors:
        return ["actors: none has reported"]
    silent = sum(a["last_seen_seconds"] > SILENT_S for a in actors)
    lines = [
        f"actors: {len(actors)} ({silent} silent for over {SILENT_S:g} s), "
        f"{sum(a['envs'] for a in actors):,} envs, "
        f"{sum(a['env_steps_per_second'] for a in actors):,.0f} env steps/s in all",
        f"  {'name':<28} {'host':<16} {'envs':>5} {'env steps':>12} {'steps/s':>9} "
        f"{'weights':>8} {'seen':>8} {'streams':>7} {'reconnects':>10} {'resent':>7}",
    ]
    for a in actors:
        seen = a["last_seen_seconds"]
        lines.append(
            f"  {a['name'][:28]:<28} {a['host'][:16]:<16} {a['envs']:>5} {a['env_steps']:>12,} "
            f"{a['env_steps_per_second']:>9,.0f} {'v' + str(a['param_version']):>8} "
            f"{seen:>6.1f} s {a['streams']:>7} {a['reconnects']:>10,} {a['chunks_resent']:>7,}"
            + ("  SILENT" if seen > SILENT_S else "")
        )
    return lines


def format_checkpoints(c: dict) -> str:
    if not c["directory"]:
        return "checkpoints: none (no --checkpoint-dir)"
    age = c["last_written_age_seconds"]
    line = (
        f"checkpoints in {c['directory']}: {c['written']:,} written, {c['failed']:,} failed, "
        + ("none since the start" if age < 0 else f"the last {age:.0f} s ago")
        + f"; {c['free_bytes'] / 2**20:,.0f} MiB free"
        + (f", the last took {c['last_bytes'] / 2**20:,.1f} MiB" if c.get("last_bytes") else "")
        + (
            f"; {c['removed_for_room']:,} older removed to make room"
            if c.get("removed_for_room")
            else ""
        )
    )
    if c["last_error"]:
        line += f"\n  FAILING: {c['last_error']} (the server serves on and tries again)"
    line += f"\n  restored at start: {c['restored'] or 'none'}"
    return line + "".join(f"\n  passed over at start: {s}" for s in c["skipped"])


def format_info(info: dict, rates: dict | None = None) -> str:
    limits = info["limits"]
    lines = [
        f"uptime {info['uptime_seconds']:.0f} s   control port "
        f"{info.get('control_port') or 'none'}   writers {info['writers']}   "
        f"samplers {info['samplers']}   streams {info['writers'] + info['samplers']} of "
        f"{limits['max_streams']:,} (refused {limits['refused_streams']:,})   inserts pending "
        f"{limits['pending_insert_bytes']:,} of {limits['max_pending_insert_bytes']:,} bytes "
        f"(refused {limits['refused_inserts']:,})",
        f"episodes of gone writers: {limits['episodes_awaiting_writer']:,} awaiting them "
        f"(for {limits['writer_grace_s']:g} s), {limits['episodes_abandoned']:,} ended unclaimed",
    ]
    lines.append(format_checkpoints(info["checkpoints"]))
    auth = info["auth"]
    lines.append(
        "security: "
        + ("tokens with roles" if auth["tokens"] else "no tokens")
        + (", mutual TLS" if auth["mutual_tls"] else ", TLS" if auth["tls"] else ", plaintext")
        + f"; refused: {auth['unauthenticated']:,} unauthenticated, "
        f"{auth['permission_denied']:,} not allowed by their role"
    )
    params = info["params"]
    age = params["age_seconds"]
    lines.append(
        f"params: version {params['version']}, {params['size_bytes']:,} bytes, "
        + ("never set" if age < 0 else f"set {age:.1f} s ago")
        + "".join(f", {k} {v}" for k, v in sorted(params["metadata"].items()))
    )
    episodes = info["episodes"]
    scores = [e["score"] for e in episodes["recent"]]
    if scores:
        lines.append(
            f"episodes: {episodes['reported']:,} reported, {episodes['actors']} actors active; "
            f"last {len(scores)}: mean {sum(scores) / len(scores):.1f} pipes, max {max(scores)}"
        )
    else:
        lines.append("episodes: none reported yet")
    rungs = episodes["rungs"]
    if len(rungs) > MAX_RUNGS_SHOWN:  # a decaying temperature: a new one every few episodes
        lines.append(f"score by temperature: {len(rungs)} temperatures seen (a decay)")
    elif len(rungs) > 1:  # an exploration ladder
        lines.append("score by temperature (its last episodes, up to 20 each):")
        lines += [
            f"  {'greedy' if r['exploration'] == 0 else format(r['exploration'], '.4g'):>8}: "
            f"mean {r['recent_mean_score']:.1f} pipes, max {r['recent_max_score']} "
            f"({r['episodes']:,} episodes)"
            for r in rungs
        ]
    for t in info["tables"]:
        size, stored, raw = t["size"], t["stored_bytes"], t["raw_bytes"]
        observed = t["samples"] / max(1, t["inserts"])
        shape = f"an item stacks {t['stack']} steps and looks {t['horizon']} ahead"
        if t.get("sequence_length"):
            shape = (
                f"an item is a sequence of {t['sequence_length']} steps, one every "
                f"{t['sequence_period']}"
            )
        lines += [
            f"table {t['name']}: {size:,} / {t['max_size']:,} items, "
            f"{t['episodes']:,} episodes, {t['chunks']:,} chunks; {shape}",
            f"  inserts {t['inserts']:,}  samples {t['samples']:,}  "
            f"deletes {t['deletes']:,}  samples/insert {observed:.2f}",
            f"  limiter: spi {t['samples_per_insert']:g}, min_size {t['min_size_to_sample']}, "
            f"min_diff {t['min_diff']:g}, max_diff {t['max_diff']:g}; now "
            f"{_count(t['insertable_now'])} items may go in, "
            f"{_count(t['sampleable_now'])} be sampled",
            f"  blocked: inserting {t['blocked_insert_seconds']:.1f} s "
            f"({t['waiting_inserts']} now), sampling {t['blocked_sample_seconds']:.1f} s "
            f"({t['waiting_samples']} now)",
            f"  stored {stored:,} bytes ({stored / max(1, size):.0f} per item), "
            f"raw {raw:,} ({raw / max(1, stored):.2f}x); codebook {t['codebook_values']:,} "
            f"of 65,535 values, {t['escaped_values']:,} escaped past it",
            *(
                f"  field {name}: {s['form']}; {s['stored_bytes']:,} bytes stored of "
                f"{s['raw_bytes']:,} raw"
                for name, s in t["storage"].items()
            ),
            f"  resent by writers that reconnected: {t['duplicate_chunks']:,} chunks "
            f"({t['duplicate_items']:,} items) it had already; {t['episodes_lost']:,} chunks "
            "of episodes it could not continue (sent on as new episodes)",
            f"  sampler {t['sampler'] or 'uniform'}"
            + (f" (exponent {t['priority_exponent']:g})" if t["sampler"] == "prioritized" else "")
            + f", remover {t['remover'] or 'fifo'}; priorities min {t['priority_min']:.4g}, "
            f"mean {t['priority_mean']:.4g}, max {t['priority_max']:.4g}; "
            f"{t['priority_updates']:,} set, {t['deleted_by_key']:,} items deleted by key, "
            f"{t['unknown_keys']:,} keys not held",
        ]
        if rates and t["name"] in rates:
            r = rates[t["name"]]
            lines.append(f"  rates: {r['inserts']:,.0f} inserts/s, {r['samples']:,.0f} samples/s")
            if math.isfinite(t["max_diff"]):
                lines.append(
                    f"  at {t['samples_per_insert']:g} samples per insert, that sampling admits "
                    f"{r['samples'] / t['samples_per_insert']:,.0f} env steps/s from all actors"
                )
    lines += format_fleet(info["actors"])
    return "\n".join(lines)


def show(client, as_json: bool, watch: float | None, stop: threading.Event) -> int:
    """ServerInfo once, or every ``watch`` s until ``stop`` is set (the caller sets it on
    Ctrl-C or SIGTERM: between two refreshes, never inside a gRPC call)."""
    info = info_dict(client.server_info())
    if as_json or not watch:
        print(json.dumps(_json_safe(info)) if as_json else format_info(info))
        return 0
    print(format_info(info), flush=True)
    while True:
        before, start = info, time.monotonic()
        if stop.wait(watch):
            return 0
        info = info_dict(client.server_info())
        elapsed = time.monotonic() - start
        rates = {
            t["name"]: {key: (t[key] - b[key]) / elapsed for key in ("inserts", "samples")}
            for t, b in zip(info["tables"], before["tables"], strict=True)
        }
        print("\033[2J\033[H" + format_info(info, rates), flush=True)
