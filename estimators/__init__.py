"""Odometry estimators and trajectory sources, found by name behind one interface.

Estimators subclass :class:`kittiodom.estimators.base.Estimator`; trajectory sources (``file``)
:class:`kittiodom.estimators.base.TrajectorySource`. Built-ins are listed in
:mod:`kittiodom.estimators.registry`; third-party packages add theirs through the
``kittiodom.estimators`` entry-point group. Parameters are configurations
(:func:`kittiodom.estimators.base.configuration`), validated alike from strings, files and code.
"""
