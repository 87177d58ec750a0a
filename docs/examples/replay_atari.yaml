# The replay server of docs/examples/replay_atari.py: ALE Pong frames, 4 stacked in the table.
#   flappy-dist server --config docs/examples/replay_atari.yaml --port 8000
replay:
  tables:
    - name: atari
      max_size: 100000
      sampler: prioritized      # item i drawn with p_i^0.6 / sum p^0.6
      priority_exponent: 0.6
      remover: fifo
      rate_limiter: {min_size_to_sample: 1000}
      signature:
        stacked: obs            # each frame stored once; an item reads the 4 ending at t
        stack: 4                # and, for next_obs, the 4 ending at t + 1
        fields:
          # lz4, one block a frame: an 84x84 Pong frame of 7,056 B takes ~175 B (auto, the
          # default, chooses it too: docs/replay.md, "How a table stores a field")
          obs: {dtype: uint8, shape: [84, 84], codec: lz4}
          action: {dtype: int64}
          reward: {dtype: float32}
          terminal: {dtype: bool}
