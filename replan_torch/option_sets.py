"""MORE's named option sets (Hüttenrauch & Neumann 2024), shared by the trainer and the benchmarks.

Examples:
    >>> more_arguments("path", 0.5)
    {'epsilon': 0.5, 'entropy_control': 'path'}
    >>> more_arguments("split-cas", 0.5)
    {'epsilon_mean': 0.5, 'epsilon_cov': 0.1, 'entropy_control': 'cas'}
"""

from __future__ import annotations

# Options of replan_torch.MORE per set; "thesis" is MORE as the thesis ran it. "split" is no
# MORE argument: it stands for the split KL bounds, which scale with epsilon (more_arguments).
MORE_OPTION_SETS = {
    "thesis": {},
    "path": {"entropy_control": "path"},
    "split-path": {"split": True, "entropy_control": "path"},
    "all": {
        "split": True,
        "entropy_control": "path",
        "return_transform": "robust",
        "model_structure": "auto",
        "model_prior": 0.1,
    },
}
# The same with CAS-MORE's step-size control (MORE's entropy_control="cas") for the path.
MORE_OPTION_SETS["cas"] = dict(MORE_OPTION_SETS["path"], entropy_control="cas")
MORE_OPTION_SETS["split-cas"] = dict(MORE_OPTION_SETS["split-path"], entropy_control="cas")
MORE_OPTION_SETS["all-cas"] = dict(MORE_OPTION_SETS["all"], entropy_control="cas")


def more_arguments(name: str, epsilon: float) -> dict:
    """The keyword arguments of :class:`~replan_torch.MORE` for option set ``name`` and KL bound ``epsilon``.

    A split set bounds the mean's KL by ``epsilon`` and the covariance's by ``epsilon / 5``
    (``epsilon_mean``, ``epsilon_cov``) instead of passing ``epsilon``.
    """
    options = dict(MORE_OPTION_SETS[name])
    if options.pop("split", False):
        return dict(epsilon_mean=epsilon, epsilon_cov=epsilon / 5, **options)
    return dict(epsilon=epsilon, **options)
