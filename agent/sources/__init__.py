"""Frame sources behind one protocol (`base.Source`), made by `factory.make_source`: `sim`, `zenoh`, `kitti`."""
