"""Evaluation protocols: policy-only episodes on a plant that training never touches.

:func:`evaluate_rotation` (the paper's 5-episode protocol, optionally until N successes),
:func:`evaluate_continuous` and :func:`evaluate_consecutive` (N rotations in a row; drops reset and are
counted), :func:`evaluate_time_to_fall` (fixed-length episodes: the time until the object drops),
:func:`evaluate_reorientation` (goal reaching); :class:`LiveView` streams plant steps to rerun.
"""
from torchrl_mpc.evaluation.live_view import LiveView, LiveViewTap, view_columns
from torchrl_mpc.evaluation.protocols import (evaluate_consecutive, evaluate_continuous, evaluate_reorientation,
                                              evaluate_rotation, evaluate_time_to_fall)

__all__ = ["LiveView", "LiveViewTap", "evaluate_consecutive", "evaluate_continuous", "evaluate_reorientation",
           "evaluate_rotation", "evaluate_time_to_fall", "view_columns"]
