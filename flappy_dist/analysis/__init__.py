"""Reading what a policy does: evaluation on fixed seeds, analyses of its games, figures, play."""
