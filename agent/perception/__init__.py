"""What the robot perceives around it: the BEV map, and the tracks of other vehicles (docs/architecture.md, stages 4-5)."""
