# A config small enough for integration tests: a few seconds of real training.
model: {frames: 4, embed_dim: 16, num_heads: 2, head_dim: 8, num_layers: 1, ff_mult: 2}
actor: {envs: 4, warmup_steps: 40, param_pull_steps: 40, chunk_length: 16, temp_decay: 0.999}
learner:
  batch_size: 32
  train_steps: 150
  warmup_steps: 10
  publish_every_updates: 10
  checkpoint_every_updates: 50
  log_every_updates: 10
replay:
  tables:
    - name: experience
      max_size: 20000
      rate_limiter: {samples_per_insert: 8, min_size_to_sample: 100, error_buffer: 400}
      signature:
        stack: 4
        fields:
          obs: {dtype: float32, shape: [180]}
          action: {dtype: int64}
          reward: {dtype: float32}
          terminal: {dtype: bool}
