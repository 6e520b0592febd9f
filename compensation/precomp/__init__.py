"""Pre-compensation: the IK QP on the burr pose and the pre-compensated plan."""
