# The replay server of docs/examples/replay_cartpole.py: CartPole-v1 transitions, drawn by
# priority.   flappy-dist server --config docs/examples/replay_cartpole.yaml --port 8000
replay:
  tables:
    - name: cartpole
      max_size: 50000
      sampler: prioritized      # item i drawn with p_i^0.6 / sum p^0.6
      priority_exponent: 0.6
      remover: fifo
      # sampling waits for 500 items (Reverb's MinSize). One loop that both writes and samples
      # keeps its own ratio; actors and learners in processes of their own would rather set
      # {samples_per_insert: 8, min_size_to_sample: 500, error_buffer: 800} (docs/replay.md)
      rate_limiter: {min_size_to_sample: 500}
      signature:
        stacked: obs            # batches hold obs and next_obs, one step apart
        stack: 1                # no frame stacking
        fields:
          obs: {dtype: float32, shape: [4]}
          action: {dtype: int64}
          reward: {dtype: float32}
          terminal: {dtype: bool}
