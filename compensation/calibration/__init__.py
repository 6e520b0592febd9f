"""Calibration and registration: pivot (Modified Least Squares), paired-point, robot-tracker and patient registration,
stiffness identification, their files and live capture."""
