"""Implant shape -> cavity -> layered concentric path -> force-limited feeds -> Cartesian-limited timing.

``make_plan(mesh, PlanParams(...))`` does it all and returns a ``Plan``."""

from ronaf.planner.plan import Plan, PlanParams, make_plan

__all__ = ["Plan", "PlanParams", "make_plan"]
