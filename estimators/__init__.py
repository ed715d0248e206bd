"""Odometry estimators behind one interface (:class:`estimators.base.Estimator`).

Built-in estimators are listed in :mod:`estimators.registry`; third-party packages add theirs
through the ``kittiodom.estimators`` entry-point group.
"""
