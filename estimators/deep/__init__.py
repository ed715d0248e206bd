"""The paper's hierarchical deep odometry model (PointNet++ / FlowNet3D, PyTorch).

Modules (each imports torch itself; importing this package does not):

- :mod:`estimators.deep.layers`: FPS, ball query, kNN, grouping, set abstraction, flow embedding;
- :mod:`estimators.deep.config`: model / training configuration dataclasses and presets;
- :mod:`estimators.deep.model`: the Siamese registration network;
- :mod:`estimators.deep.loss`: label encoding, uncertainty-weighted loss, adaptive OHEM;
- :mod:`estimators.deep.train`: hierarchical training (``kittiodom train``);
- :mod:`estimators.deep.checkpoint`: saving and loading trained runs;
- :mod:`estimators.deep.estimator`: the ``deep`` and ``deep+icp`` estimators.

See ``docs/deep.md``.
"""
