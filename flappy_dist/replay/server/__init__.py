"""The replay server's part: the process (``process.py``: ports, event loop, timers), the
service's handlers, tables over rings of items and their chunks, selectors and their trees,
rate limiters, checkpoints, tokens, the control plane and metrics. The client's part (client,
writer, sampler) never imports it; both share the contracts (replay/protocol.py, spec.py,
chunk_codec.py, tls.py) and the storage forms (replay/storage/)."""
