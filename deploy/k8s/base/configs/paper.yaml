# The paper's settings (Table 4), with private zone 15 (its best) and T = 16.
model:
  frames: 16          # frame_stack: the episodic memory
  embed_dim: 128
  num_heads: 6
  head_dim: 128       # 128 dims per head (Q/K/V 128 -> 768): 1,081,347 parameters
  num_layers: 2
  ff_mult: 4
  reduction: avg      # global average pooling, the paper's best
  dropout: 0.0
actor:
  envs: 1             # the released trainer: one env per actor process
  private_zone: 15
  warmup_steps: 1000  # random actions first, = min_size_to_sample
  temp_init: 0.5
  temp_min: 0.01
  temp_decay: 0.999999
  param_pull_steps: 400
  chunk_length: 64
learner:
  batch_size: 256
  train_steps: 1000000
  learning_rate: 0.0003
  warmup_steps: 1000
  weight_decay: 0.0001
  global_clipnorm: 1.0
  gamma: 0.99
  tau: 0.005
  publish_every_updates: 100
  checkpoint_every_updates: 10000
  log_every_updates: 100
replay:
  # with --checkpoint-dir (flappy-dist run gives one): a checkpoint this often, in seconds
  # (1M items: ~340 MB, a few seconds each)
  checkpoint_every_s: 300
  tables:
    - name: experience
      max_size: 1000000
      sampler: uniform
      remover: fifo
      max_times_sampled: 0   # 0: items leave only by FIFO eviction
      # 32 samples per insert with 10% tolerance; sampling starts at 1000 items (actor warm-up).
      rate_limiter: {samples_per_insert: 32, min_size_to_sample: 1000, error_buffer: 3200}
      signature:
        stacked: obs        # each item stacks 16 LIDAR frames: the episodic memory
        stack: 16
        fields:
          obs: {dtype: float32, shape: [180]}
          action: {dtype: int64}
          reward: {dtype: float32}
          terminal: {dtype: bool}
