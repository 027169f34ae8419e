"""MORE option sets the benchmark pages share (keyword arguments of ``replan_torch.MORE``)."""

# The thesis's MORE (SPEC §4: epsilon 0.5, gamma 0.99) with h0 far below any entropy these
# runs reach: the library default h0 = -75 alone would stop d = 10 short of 1e-8.
THESIS = dict(epsilon=0.5, gamma=0.99, h0=-300.0)
PATH = dict(epsilon=0.5, entropy_control="path")
ALL_OPTIONS = dict(
    epsilon_mean=0.5,
    epsilon_cov=0.1,
    entropy_control="path",
    return_transform="robust",
    model_structure="auto",
    model_prior=0.1,
)
# The same with CAS-MORE's step-size control instead of the library's path.
CAS = dict(PATH, entropy_control="cas")
ALL_OPTIONS_CAS = dict(ALL_OPTIONS, entropy_control="cas")
