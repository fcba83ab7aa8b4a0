"""The learner's side of the world model: training pairs, objective, trainer, its round, and evaluation."""
