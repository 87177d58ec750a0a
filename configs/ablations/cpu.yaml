# Variants for `flappy-dist ablate --variants configs/ablations/cpu.yaml` (`make ablate`), each a
# list of --set overrides of --config (cpu). "recipe" is the candidate: the exploration ladder,
# 5-step returns, learning rate 1e-3 and 8 samples per insert; every other variant takes one of
# its parts back to what cpu.yaml had, or adds one lever. docs/results.md has their table.
recipe: &recipe
  - actor.exploration=ladder
  - actor.temp_init=0.2
  - actor.temp_min=0.002
  - learner.n_step=5
  - learner.learning_rate=0.001
  - "replay.tables.0.rate_limiter={samples_per_insert: 8, min_size_to_sample: 1000, error_buffer: 800}"
one-step:  # 1-step targets, as the paper
  [actor.exploration=ladder, actor.temp_init=0.2, actor.temp_min=0.002, learner.learning_rate=0.001,
   "replay.tables.0.rate_limiter={samples_per_insert: 8, min_size_to_sample: 1000, error_buffer: 800}"]
decay:  # one temperature for all envs, 0.5 x 0.999975 per env step (cpu.yaml before)
  [actor.exploration=decay, actor.temp_init=0.5, actor.temp_min=0.01, actor.temp_decay=0.999975,
   learner.n_step=5, learner.learning_rate=0.001,
   "replay.tables.0.rate_limiter={samples_per_insert: 8, min_size_to_sample: 1000, error_buffer: 800}"]
lr-3e-4:
  [actor.exploration=ladder, actor.temp_init=0.2, actor.temp_min=0.002, learner.n_step=5,
   "replay.tables.0.rate_limiter={samples_per_insert: 8, min_size_to_sample: 1000, error_buffer: 800}"]
spi-32:  # the paper's ratio
  [actor.exploration=ladder, actor.temp_init=0.2, actor.temp_min=0.002, learner.n_step=5,
   learner.learning_rate=0.001]
double:
  [actor.exploration=ladder, actor.temp_init=0.2, actor.temp_min=0.002, learner.n_step=5,
   learner.learning_rate=0.001, learner.double=true,
   "replay.tables.0.rate_limiter={samples_per_insert: 8, min_size_to_sample: 1000, error_buffer: 800}"]
frames-4:  # T = 4: a cheaper update
  [actor.exploration=ladder, actor.temp_init=0.2, actor.temp_min=0.002, learner.n_step=4,
   learner.learning_rate=0.001, model.frames=4, replay.tables.0.signature.stack=4,
   "replay.tables.0.rate_limiter={samples_per_insert: 8, min_size_to_sample: 1000, error_buffer: 800}"]
