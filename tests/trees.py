"""Comparison of parameter trees: equal structure (every key path), then leaf by leaf."""

import jax
import numpy as np


def assert_trees_close(actual, expected, rtol=0.0, atol=0.0, transform=None):
    """Asserts that two pytrees have the same key paths and that each leaf matches.

    ``transform`` maps each expected leaf before the comparison (e.g. a rounding);
    ``rtol = atol = 0`` asks for exact equality. The failure names the leaf's path.
    """
    paths_a = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(actual)]
    paths_b = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(expected)]
    assert paths_a == paths_b, f"trees differ: only in actual {sorted(set(paths_a) - set(paths_b))}, " + (
        f"only in expected {sorted(set(paths_b) - set(paths_a))}"
    )
    for path, a, b in zip(paths_a, jax.tree.leaves(actual), jax.tree.leaves(expected), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        if transform is not None:
            b = transform(b)
        assert a.shape == b.shape and a.dtype == b.dtype, f"{path}: {a.shape} {a.dtype} against {b.shape} {b.dtype}"
        np.testing.assert_allclose(a, b, rtol=rtol, atol=atol, err_msg=path)


def trees_equal(a, b) -> bool:
    """Whether two pytrees have the same structure and bit-equal leaves."""
    try:
        assert_trees_close(a, b)
    except AssertionError:
        return False
    return True
