"""Training samples: BEV crops and trajectories, finalised once the future horizon is driven (docs/architecture.md, stage 6)."""
