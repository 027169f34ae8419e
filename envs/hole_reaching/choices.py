"""Hole reaching's named choices (what a trainer's options check against)."""

VARIANTS = ("static", "perturbed", "partial")
# Ways to keep the replanned movement near the first plan (thesis §6; see HoleReachingEnv).
BOUNDS = ("none", "goal", "box", "safe")
