"""Implant shape -> cavity -> layered concentric path -> force-limited feeds -> timing."""
