"""Frame sources behind one protocol: `sim` (default), `zenoh` (a live robot), `kitti` (recorded)."""
