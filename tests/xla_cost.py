"""What XLA's cost analysis counts for a compiled function (the layer and model tests' FLOP bounds)."""

import jax


def flops(function, *args) -> float:
    """Floating-point operations of ``jax.jit(function)`` compiled for ``args`` (arrays or shape structs)."""
    cost = jax.jit(function).lower(*args).compile().cost_analysis()
    return (cost[0] if isinstance(cost, list) else cost)["flops"]
