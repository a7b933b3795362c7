"""The depth term as it was before it grew strong enough to solve some restart cases by
itself (`edgemocap.depth_term` module doc): few points, weight 320, two rounds of three LM
linearisations each, no early stop; and the solver weights of that time (smoothness 1, prior
20 and markers 1.25, against 8, 10 and 0.5 now: `solver.LAMBDA_SMOOTH`, `LAMBDA_PRIOR`,
`LAMBDA_MARKERS`). The restart tests keep them for the case each restart was made for, then
check the shipped tracker without the restart."""

from dataclasses import replace

from edgemocap.depth_term import DepthTermParams

EARLY_LAMBDA_SMOOTH = 1.0
EARLY_LAMBDA_PRIOR = 20.0
EARLY_LAMBDA_MARKERS = 1.25


def sparse_depth_term(n_points: int) -> DepthTermParams:
    """That term with n_points depth points (160 and 240 were shipped in turn)."""
    return DepthTermParams(n_points=n_points, weight=320.0, rounds=2, iterations=3,
                           stop_converged=False)


def early_params(params):
    """EstimatorParams `params` with the early solver weights."""
    return replace(params, solver=replace(params.solver, lambda_smooth=EARLY_LAMBDA_SMOOTH,
                                          lambda_prior=EARLY_LAMBDA_PRIOR,
                                          lambda_markers=EARLY_LAMBDA_MARKERS))


def early_options(options):
    """TrackerOptions `options` with the early solver weights."""
    return replace(options, prior_weight=EARLY_LAMBDA_PRIOR,
                   smoothness_weight=EARLY_LAMBDA_SMOOTH, markers_weight=EARLY_LAMBDA_MARKERS)
