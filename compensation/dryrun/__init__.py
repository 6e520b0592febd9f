"""The dry run: the workflow on the simulated cell, lockstep, scoring and the report."""
