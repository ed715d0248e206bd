"""The paper's hierarchical deep odometry model (PointNet++ / FlowNet3D, PyTorch).

Modules (each imports torch itself; importing this package does not):

- :mod:`kittiodom.estimators.deep.layers`: FPS, ball query, kNN, grouping, set abstraction, flow embedding;
- :mod:`kittiodom.estimators.deep.config`: model / training configuration dataclasses and presets;
- :mod:`kittiodom.estimators.deep.model`: the Siamese registration network;
- :mod:`kittiodom.estimators.deep.loss`: label encoding, uncertainty-weighted loss, adaptive OHEM;
- :mod:`kittiodom.estimators.deep.train`: hierarchical training (``kittiodom train``);
- :mod:`kittiodom.estimators.deep.checkpoint`: saving and loading trained runs;
- :mod:`kittiodom.estimators.deep.estimator`: the ``deep`` and ``deep+icp`` estimators.

See ``docs/deep.md``.
"""
