# A small motion transformer and budget meant to learn on 2 CPU cores (a starting point: the
# next step tunes it). 62,275 parameters; about an hour of training.
model:
  frames: 8
  embed_dim: 64
  num_heads: 4
  head_dim: 16
  num_layers: 1
  ff_mult: 4
  reduction: avg
  dropout: 0.0
actor:
  envs: 16
  private_zone: 15
  warmup_steps: 1000
  temp_init: 0.5
  temp_min: 0.01
  temp_decay: 0.999987    # 0.5 -> 0.02 in 300k env steps (~17 min at ~290 env steps/s)
  param_pull_steps: 400
  chunk_length: 64
learner:
  batch_size: 256
  train_steps: 120000    # the cosine schedule ends near the hour (~35 updates/s here)
  learning_rate: 0.0003
  warmup_steps: 1000
  weight_decay: 0.0001
  global_clipnorm: 1.0
  gamma: 0.99
  tau: 0.005
  publish_every: 50
  checkpoint_every: 2000
  log_every: 100
replay:
  tables:
    - name: experience
      max_size: 200000
      rate_limiter: {samples_per_insert: 32, min_size_to_sample: 1000, error_buffer: 3200}
      signature:
        stack: 8
        fields:
          obs: {dtype: float32, shape: [180]}
          action: {dtype: int64}
          reward: {dtype: float32}
          terminal: {dtype: bool}
