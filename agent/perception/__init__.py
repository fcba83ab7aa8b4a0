"""What the robot perceives: the BEV map and the tracks of other vehicles (docs/architecture.md, stages 4-5)."""
