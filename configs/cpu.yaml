# A small motion transformer and budget that learns on 2 CPU cores within the hour
# (docs/results.md): 62,275 parameters, batch 128, 32 samples per insert.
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
  temp_decay: 0.999975    # 0.5 -> 0.02 in 129k env steps, 0.01 at 156k (~10 min at ~250/s)
  param_pull_steps: 400
  chunk_length: 64
learner:
  batch_size: 128        # twice the updates of 256 for the same samples/s: learnt faster
  threads: 1             # served, one trains as fast as two and leaves a core to the server
                         # and actors (docs/benchmarks.md); the shipped run used two
  train_steps: 200000    # the cosine schedule ends before the hour (~60 updates/s here)
  learning_rate: 0.0003
  warmup_steps: 1000
  weight_decay: 0.0001
  global_clipnorm: 1.0
  gamma: 0.99
  tau: 0.005
  publish_every_updates: 100
  checkpoint_every_updates: 4000
  log_every_updates: 100
  seed: 1                # the networks' initialisation: runs of one seed start alike
replay:
  # with --checkpoint-dir (flappy-dist run gives one): a checkpoint this often, in seconds
  # (a 200k-item table: ~60 MB, well under a second)
  checkpoint_every_s: 60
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
