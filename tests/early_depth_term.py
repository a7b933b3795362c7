"""The depth term as it was before it grew strong enough to solve some restart cases by
itself (`edgemocap.depth_term` module doc): few points, weight 320, two rounds of three LM
linearisations each, no early stop. The restart tests keep it for the case each restart was
made for, then check the shipped term without the restart."""

from edgemocap.depth_term import DepthTermParams


def sparse_depth_term(n_points: int) -> DepthTermParams:
    """That term with n_points depth points (160 and 240 were shipped in turn)."""
    return DepthTermParams(n_points=n_points, weight=320.0, rounds=2, iterations=3,
                           stop_converged=False)
