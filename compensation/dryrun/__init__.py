"""The dry run: the whole workflow against the simulated cell, five ways, with a report.

1. Calibrate on the simulated cell as a user would: the tool by pivoting in a divot, robot-tracker
   registration from tool-tip points, the stiffness from pushes measured through those two, the
   patient/implant frame from landmarks touched with the burr (seen by the tracker). Only what the
   sensors report is used.
2. Plan with what was identified, then stream each variant through the real service code over
   embedded zenoh (lockstep with the simulated clock, so faster than real time) into the simulated
   cell, whose world ([sim], docs/SIMULATOR.md) is not built from ronaf's models: none, paper
   (the paper's system: no tip correction; its estimator is scored), paper-tip (the tip corrected
   from the measured force through the paper's diagonal stiffness), precomp (pre-compensation
   alone), full (pre-compensation + online correction from F/T and tracker).
3. Score against the plan as registered and as it truly lies, write metrics.json and a
   self-contained report.html; over several seeds, the median and the worst.
"""
