"""dslp agent: the robot process (sources, SLAM, BEV, samples, inference, lane graphs, bus, viz)."""
