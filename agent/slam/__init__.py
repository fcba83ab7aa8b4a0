"""SLAM: kiss-icp odometry (in a worker process), the gtsam pose graph and its loop closures (docs/architecture.md, stages 2-3)."""
