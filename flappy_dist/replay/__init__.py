"""The replay server any RL code installs (no torch), laid out by side: the shared contracts as
leaves (protocol.py: wire constants, errors; spec.py: signature, table config, rate limiter
config; chunk_codec.py: a step's fields as wire columns; tls.py: certificates and what a TLS
failure means), the client's part here (client, writer, sampler, priority_stream,
process_sampler, tensors, stats), the server's in server/, the storage forms in storage/."""
