# Variants for `flappy-dist ablate --variants configs/ablations/cpu.yaml` (`make ablate`), each a
# list of --set overrides of configs/cpu.yaml: "recipe" is cpu.yaml as it is (T = 4, the
# exploration ladder, 4-step returns, learning rate 1e-3, 2 samples per insert); every other
# variant takes one of its parts back or adds one lever. docs/results.md has what they gave
# (the 2026-12-17 table ran the variants of commit e00ac44, relative to the cpu.yaml before).
recipe: []
one-step: [learner.n_step=1]
decay: [actor.exploration=decay, actor.temp_init=0.5, actor.temp_min=0.01, actor.temp_decay=0.999975]
lr-3e-4: [learner.learning_rate=0.0003]
spi-32:
  - "replay.tables.0.rate_limiter={samples_per_insert: 32, min_size_to_sample: 1000, error_buffer: 3200}"
double: [learner.double=true]
frames-8: [model.frames=8, replay.tables.0.signature.stack=8]
prioritized:  # prioritized replay: a = 0.6, b from 0.4 to 1 over the budget
  - "learner.prioritized={priority_exponent: 0.6, importance_exponent: [0.4, 1.0], epsilon: 0.001}"
