"""Evaluation: devkit-exact KITTI drift, ATE, RTE/RRE, plots and result files.

Metrics are small functions over :class:`kittiodom.trajectory.Trajectory` objects of camera-0
poses; :func:`kittiodom.eval.metrics.evaluate_sequence` computes them all for one sequence.
"""
