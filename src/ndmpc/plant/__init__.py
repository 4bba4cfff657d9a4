"""The plant: ground truth (the vehicles' kinematics) and the emulated inter-vehicle network."""
