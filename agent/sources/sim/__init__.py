"""The simulated world: SUMO roads and traffic, a 2.5D town scene, lidar, camera model, detections."""
