"""Pure physical models: the robot, compliance, milling force and stock, sensors, the simulated cell."""
