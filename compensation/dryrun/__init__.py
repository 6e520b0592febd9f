"""The dry run: the whole workflow against the simulated cell, four ways, with a report.

1. Calibrate on the simulated cell as a user would: the stiffness from pushes, the tool by pivoting,
   robot-tracker registration from tool-tip points, the patient/implant frame from landmarks
   touched with the burr (seen by the tracker). Nothing of the simulator's truth is used after that.
2. Plan with what was identified, then stream each variant through the real service code over
   embedded zenoh (two peer sessions on loopback, lockstep with the simulated clock, so faster
   than real time) into the simulated cell, whose "true" parameters come from the config's [sim]:
   none (no compensation), paper (the paper's diagonal stiffness, correction from the measured
   force only), precomp (pre-compensation alone), full (pre-compensation + online correction from
   F/T and tracker).
3. Score against the plan and write metrics.json and a self-contained report.html.
"""
