"""Odometry estimators behind one interface (:class:`kittiodom.estimators.base.Estimator`).

Built-in estimators are listed in :mod:`kittiodom.estimators.registry`; third-party packages add theirs
through the ``kittiodom.estimators`` entry-point group.
"""
