# Variants of configs/cpu.yaml for `flappy-dist ablate --variants configs/ablations/cpu.yaml`
# (`make ablate`): each a list of --set overrides (docs/results.md has the table they gave).
baseline: []
