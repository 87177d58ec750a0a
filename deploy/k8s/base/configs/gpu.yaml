# The paper's model (Table 4) with the learner on a GPU: the device, bfloat16 autocast and
# torch.compile, a budget in wall-clock time (60 minutes; or the paper's 1e6 updates, whichever
# comes first) and the levers the CPU ablation found (docs/results.md): the exploration ladder
# (a per-env temperature across the fleet: the paper's decay per actor step would still be at
# 0.15 after a 15-minute run of many actors) and 5-step returns. `flappy-dist bench learner
# --configs gpu --device cuda` (`make gpu-check`) says how many updates/s the card gives and
# how many actors of 16 envs feed it at 32 samples per insert. Not yet run on a GPU here.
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
  envs: 16            # batched inference (the released trainer: one env per actor process)
  private_zone: 15
  warmup_steps: 1000  # random actions first, = min_size_to_sample
  exploration: ladder # every env of the fleet its own temperature, 0.2 down to 0.002, one greedy
  temp_init: 0.2
  temp_min: 0.002
  ladder_greedy: 1
  param_pull_steps: 400
  chunk_length: 64
learner:
  batch_size: 256
  train_steps: 1000000
  train_minutes: 60   # whichever comes first; `run --minutes M` sets this alone
  learning_rate: 0.0003
  warmup_steps: 1000
  weight_decay: 0.0001
  global_clipnorm: 1.0
  gamma: 0.99
  n_step: 5           # 5-step returns: the table's items look 5 steps ahead
  tau: 0.005
  publish_every_updates: 100
  checkpoint_every_updates: 10000
  log_every_updates: 100
  device: cuda        # auto or cpu would train here without a GPU
  bf16: true          # forward passes in bfloat16 (weights, optimizer and loss in float32)
  compile: true       # torch.compile the online and target networks
  prefetch: 8         # batches decoded on the GPU ahead of the train step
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
