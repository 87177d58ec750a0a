# A small motion transformer and a recipe that learns on 2 CPU cores (docs/results.md, chosen by
# measurement on 2026-12-17 to -20): 62k parameters over T = 4 frames, batch 128, an
# exploration ladder, 8-step returns, learning rate 1e-3, 2 samples per insert and prioritized
# replay; a budget of 60 minutes. `run --train-steps 40000` from scratch: 1,293 pipes on 20 unseen episodes with
# 8-step returns, 59.6 and 48.4 (two seeds) with 4-step returns.
model:
  frames: 4               # T = 4 (8: 33 updates/s and 2.7 pipes per crash at 7 minutes; 4: 51, 19.2)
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
  exploration: ladder     # each env of the fleet its own temperature (decay: 0 pipes per crash
  temp_init: 0.2          # at 7 minutes, the ladder 2.7): geometric 0.2 ... 0.002 over the
  temp_min: 0.002         # fleet's envs, the last one greedy
  ladder_greedy: 1
  param_pull_steps: 400
  chunk_length: 64
learner:
  batch_size: 128        # twice the updates of 256 for the same samples/s: at 60 minutes
                         # 5,444 pipes per crash where 256 made 1,480 (at 40,000 updates
                         # 256 wins: 1,506 median of 3 seeds against 834)
  threads: 1             # served, one trains as fast as two and leaves a core to the server
                         # and actors (docs/benchmarks.md)
  train_minutes: 60      # the budget: the cosine spans it whatever the machine's speed
  train_steps: null      # (`run --train-steps N` gives a budget of updates instead)
  learning_rate: 0.001   # 3e-4: 1.5 pipes per crash at 7 minutes, 1e-3: 2.7; at 40,000 updates
                         # 2e-3 won at 8:1 (53.0 against 34.8), lost at 2:1 (52.0 against 66.8)
  warmup_steps: 1000
  weight_decay: 0.0001
  global_clipnorm: 1.0
  gamma: 0.99
  n_step: 8              # 8-step returns, looking past the T = 4 frames the network sees (at
                         # 40,000 updates 1,293 pipes on 20 unseen episodes, 4-step 59.6; at
                         # T = 8 and 7 minutes, 1-step 1.1 pipes per crash, 5-step 2.7)
  double: false
  # prioritized replay (priorities |TD error| + epsilon, drawn with p^0.6, importance weights
  # annealed 0.4 -> 1.0 over the budget): at 40,000 updates 834 / 705 / 1,527 pipes per crash
  # at seeds 0 / 1 / 2 where uniform gave 161 / 1,372 / 784; at 60 minutes (seed 0) 6,909
  # against the uniform shipped model's 3,635 on the same 20 episodes (docs/results.md)
  prioritized: {priority_exponent: 0.6, importance_exponent: [0.4, 1.0], epsilon: 0.001}
  # the EMA network (the TD target and the actors' policy) moves this share to the online one
  # per update: at 40,000 updates 0.01 gave 1,209 / 1,110 / 3,654 pipes per crash at seeds
  # 0 / 1 / 2 where 0.005 gave 834 / 705 / 1,527 (docs/results.md)
  tau: 0.01
  publish_every_updates: 100
  checkpoint_every_updates: 4000
  checkpoint_every_s: 60   # and at least once a minute: a killed learner loses little
  log_every_updates: 100
  seed: 1                # the networks' initialisation: runs of one seed start alike
replay:
  # with --checkpoint-dir (flappy-dist run gives one): a checkpoint this often, in seconds
  # (a 200k-item table: ~60 MB, well under a second)
  checkpoint_every_s: 60
  tables:
    - name: experience
      max_size: 200000
      # 2 samples per insert: 64 env steps per update of 128, which one actor of 16 envs plays
      # on half a core (~5,000 env steps/s) at the same updates/s as 8 did. At 40,000 updates
      # 2 gave 63.5 and 66.8 pipes per crash, 4 gave 48.1, 8 gave 34.8 and 24.1 (seeds 1, 2);
      # 32, the paper's, 0 at 7 minutes where 8 gave 2.7 (docs/results.md)
      rate_limiter: {samples_per_insert: 2, min_size_to_sample: 1000, error_buffer: 200}
      signature:
        stack: 4
        fields:
          obs: {dtype: float32, shape: [180]}
          action: {dtype: int64}
          reward: {dtype: float32}
          terminal: {dtype: bool}
