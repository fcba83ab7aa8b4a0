"""The predictive world model: a hierarchical VAE that completes partial BEV observations (docs/method.md §12)."""
