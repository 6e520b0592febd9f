"""What ronaf believes, as pure models: the robot (Pinocchio), compliance, the milling force and the stock, poses."""
