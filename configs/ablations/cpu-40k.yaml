# Variants for `flappy-dist ablate --variants configs/ablations/cpu-40k.yaml --train-steps 40000`
# (`make ablate VARIANTS=configs/ablations/cpu-40k.yaml STEPS=40000`): what learns more per
# learner update, at the learning issue's budget of 40,000 updates. "recipe" was configs/cpu.yaml
# at 8 samples per insert, before this ablation made it 2 (spi-2): to repeat the table of
# docs/results.md, run it on that cpu.yaml (`git show 1cf81b1:configs/cpu.yaml`); the others
# give each update fresher data (fewer samples per insert: the actors play more per update)
# or take larger steps.
recipe: []
spi-4:
  - "replay.tables.0.rate_limiter={samples_per_insert: 4, min_size_to_sample: 1000, error_buffer: 400}"
spi-2:
  - "replay.tables.0.rate_limiter={samples_per_insert: 2, min_size_to_sample: 1000, error_buffer: 200}"
lr-2e-3: [learner.learning_rate=0.002]
spi-2-lr-2e-3:  # both levers that won alone
  - "replay.tables.0.rate_limiter={samples_per_insert: 2, min_size_to_sample: 1000, error_buffer: 200}"
  - learner.learning_rate=0.002
