"""Metrics and scoring against ground truth: SLAM, fields, lane graphs and lane maps (docs/method.md §10)."""
