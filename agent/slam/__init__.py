"""SLAM: kiss-icp odometry in a worker, the gtsam pose graph and loop closures (docs/architecture.md, stages 2-3)."""
