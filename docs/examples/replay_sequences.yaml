# The replay server of docs/examples/replay_sequences.py: CartPole-v1 with its velocities hidden,
# kept as sequences of 40 steps, one beginning every 20 (R2D2's are 80 every 40), drawn by
# priority.   flappy-dist server --config docs/examples/replay_sequences.yaml --port 8000
replay:
  tables:
    - name: sequences
      max_size: 5000            # sequences: 100,000 steps, each stored once
      sampler: prioritized      # sequence i drawn with p_i^0.9 / sum p^0.9 (R2D2's exponent)
      priority_exponent: 0.9
      remover: fifo
      rate_limiter: {min_size_to_sample: 50}
      signature:
        sequence: {length: 40, period: 20}  # batches hold every field (B, 40, ...) and a mask
        fields:
          obs: {dtype: float32, shape: [2]}   # the cart's position and the pole's angle
          action: {dtype: int64}
          reward: {dtype: float32}
          terminal: {dtype: bool}
