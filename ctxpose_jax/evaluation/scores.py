"""The scores of a set of pose estimates that every evaluation reports, declared once.

:func:`~ctxpose_jax.evaluation.pose_accuracy.pose_scores` computes them per object; the
per-object results of ``evaluate.py`` and of a BOP results file, their means and their
tables (:mod:`ctxpose_jax.evaluation.tables`) iterate over :data:`POSE_SCORES`. A new score
is a line here and its value in ``pose_scores``.
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ["Score", "POSE_SCORES", "pose_score_keys"]


class Score(NamedTuple):
    key: str  #: its key in the results (``results.json``, a BOP results file's scores)
    title: str  #: its column in the tables
    #: measured only where the frames' depth and the models' meshes are at hand (VSD needs renderings)
    needs_depth: bool = False


#: in table order; ``add_accuracy`` first (the tables show it for every refinement stage)
POSE_SCORES = (
    Score("add_accuracy", "ADD(-S) < 0.1 d"),  # ADD (non-symmetric) or ADD-S (symmetric) under k diameters
    Score("adds_auc", "ADD-S AUC"),  # YCB-Video's area under the ADD-S accuracy curve up to 10 cm
    Score("ar_mssd", "AR MSSD"),  # BOP's average recall of MSSD (5 % .. 50 % of the diameter)
    Score("ar_mspd", "AR MSPD"),  # BOP's average recall of MSPD (5 .. 50 px at 640 px width)
    Score("ar_vsd", "AR VSD", needs_depth=True),  # BOP's average recall of VSD (tau 5 % .. 50 %)
    Score("ar", "AR (BOP)", needs_depth=True),  # BOP's AR: the mean of the three average recalls
)


def pose_score_keys(with_depth: bool = True) -> list[str]:
    """The keys of :data:`POSE_SCORES`, those that need the depth only with ``with_depth``."""
    return [s.key for s in POSE_SCORES if with_depth or not s.needs_depth]
