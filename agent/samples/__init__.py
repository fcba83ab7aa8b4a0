"""Training samples: BEV crops and trajectories, final once their future is driven (docs/architecture.md, stage 6)."""
