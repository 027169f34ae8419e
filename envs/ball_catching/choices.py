"""Ball catching's named choices, importable without MuJoCo (what a trainer's options check against)."""

# How the trajectory is kept near the start (thesis §6): the +-10 degree box that cuts it
# (zero desired velocity where it cuts, the joints stopping there), the same box with a rate
# limit that brakes for it, the DMP goal clamped to the box, the safe DMP (replan_torch.SafeDMP
# on the box's range, braking as "brake" does) or nothing.
BOUNDS = ("box", "brake", "goal", "safe", "none")
# The transfer experiment's domains (make_domain): the lab (its recorded throws; "lab": fresh
# throws of the same thrower), the deployment, and each part of the shift between them alone
# (SHIFT_PARTS, each on fresh throws).
DOMAINS = (
    "pretrain",
    "lab",
    "deploy",
    "deploy-thrower",
    "deploy-camera",
    "deploy-lag",
    "deploy-filter",
    "deploy-servos",
)
# Where a policy learned in a domain is evaluated: pretraining, on throws it did not learn from.
HELD_OUT = {"pretrain": "lab"}
SHIFT_PARTS = ("deploy-thrower", "deploy-camera", "deploy-lag", "deploy-filter", "deploy-servos")
# The cup's contact solref per cup (envs/ball_catching/scene.py says why): the compliant cup (e ~ 0.78,
# the cited figure nearest a cup's; the default) and the hard one (e ~ 0.89, the ball on a steel block,
# with which the runs stored before it were made).
CUPS = {"compliant": "0.015 0.08", "hard": "0.02 0.04"}
# How bound="safe"'s band is kept inside the box (CatchingConfig.safe_band, safe_half_width): by the
# worst case over every command the safe DMP can produce (the default), by the tracking error of fast
# approaches to the band's edge (with which the runs stored before it were made), of the
# demonstration, or not at all.
SAFE_BANDS = ("worst", "edge", "demo", "box")
