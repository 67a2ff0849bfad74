"""A mask split where the depth jumps (``segmentation/depth_parts.py``): the parts are the
depth-smooth connected pieces, largest first, and a spilled mask's largest part is its object."""

import numpy as np
import pytest

from ctxpose_jax.segmentation import depth_parts


def _scene():
    """A 40 x 60 frame: a table 1.0 m away, an object 0.80 m away in rows 10-29, columns 10-29
    (its surface tilted: 0.4 mm a column, under any step), a neighbour 0.78 m away in columns
    35-49 touching nothing of the object's, and a segmented mask that spills from the object
    over two columns of the table."""
    depth = np.full((40, 60), 1.0)
    depth[10:30, 10:30] = 0.80 + 0.0004 * np.arange(20)[None, :]
    depth[10:30, 35:50] = 0.78
    object_mask = np.zeros((40, 60), bool)
    object_mask[10:30, 10:30] = True
    spilled = object_mask.copy()
    spilled[10:30, 30:32] = True
    return depth, object_mask, spilled


def test_steps_mark_jumps_and_missing_depth_not_slopes():
    depth, _, _ = _scene()
    depth[0, 0] = 0.0
    steps = depth_parts.depth_steps(depth, 0.02)
    assert steps[0, 0] and steps[0, 1]  # no measurement, and the pixel after it
    assert steps[10, 10] and steps[10, 30] and steps[10, 35]  # the object's and the neighbour's left edges
    assert steps[10, 20] and steps[30, 20]  # the object's upper edge and the table below it
    assert not steps[11:30, 11:30].any()  # the tilted surface is smooth
    assert steps[10, 10] == (abs(depth[10, 10] - depth[10, 9]) > 0.02)
    with pytest.raises(ValueError, match=r"depth must be \(H, W\)"):
        depth_parts.depth_steps(depth[None], 0.02)


def test_a_spilled_mask_splits_into_its_object_and_the_spill():
    depth, object_mask, spilled = _scene()
    parts = depth_parts.smooth_parts(spilled, depth, 0.02)
    assert len(parts) == 2
    sizes = [int(p.sum()) for p in parts]
    assert sizes == sorted(sizes, reverse=True)
    # The object's part: its pixels but the first row and column, which are on its step.
    np.testing.assert_array_equal(parts[0], object_mask & ~depth_parts.depth_steps(depth, 0.02))
    assert parts[0][11:30, 11:30].all() and not (parts[0] & ~object_mask).any()
    # The spill: the table's second column (the first is on the object's step).
    np.testing.assert_array_equal(np.argwhere(parts[1]), [(r, 31) for r in range(10, 30)])
    np.testing.assert_array_equal(depth_parts.largest_smooth_part(spilled, depth, 0.02), parts[0])


def test_a_larger_step_allowance_joins_the_parts_and_parts_never_leave_the_mask():
    depth, _, spilled = _scene()
    assert len(depth_parts.smooth_parts(spilled, depth, 0.25)) == 1
    for step in (0.005, 0.02, 0.25):
        parts = depth_parts.smooth_parts(spilled, depth, step)
        union = np.any(parts, axis=0)
        assert not (union & ~spilled).any()
        assert sum(int(p.sum()) for p in parts) == int(union.sum())  # disjoint


def test_a_mask_on_a_frame_edge_and_an_empty_mask():
    depth, object_mask, _ = _scene()
    corner = np.zeros_like(object_mask)
    corner[:5, :5] = True  # the table only, from the frame's first row and column
    parts = depth_parts.smooth_parts(corner, depth, 0.02)
    assert len(parts) == 1 and int(parts[0].sum()) == 25
    assert depth_parts.smooth_parts(np.zeros_like(object_mask), depth, 0.02) == []
    assert not depth_parts.largest_smooth_part(np.zeros_like(object_mask), depth, 0.02).any()
    with pytest.raises(ValueError, match="must have one shape"):
        depth_parts.smooth_parts(object_mask[:-1], depth, 0.02)
