"""The paper's hierarchical deep odometry model (PointNet++ / FlowNet3D, PyTorch).

Modules (each imports torch itself; importing this package does not):

- :mod:`~kittiodom.estimators.deep.kernels`: index selection (FPS, ball query, kNN);
- :mod:`~kittiodom.estimators.deep.layers`: shared MLP, set abstraction, flow embedding (nn modules);
- :mod:`~kittiodom.estimators.deep.runtime`: torch's threads, batch-norm folding for inference;
- :mod:`~kittiodom.estimators.deep.config`: model / training configurations and presets;
- :mod:`~kittiodom.estimators.deep.model`: the Siamese registration network;
- :mod:`~kittiodom.estimators.deep.loss`: label encoding, uncertainty-weighted loss, adaptive OHEM;
- :mod:`~kittiodom.estimators.deep.inference`: the device, moving clouds, a chain's estimate;
- :mod:`~kittiodom.estimators.deep.checkpoint`: saving and loading checkpoints and trained runs;
- :mod:`~kittiodom.estimators.deep.runfolder`: the run folder's layout and its reader (the report's);
- :mod:`~kittiodom.estimators.deep.estimator`, :mod:`~kittiodom.estimators.deep.pretrained`,
  :mod:`~kittiodom.estimators.deep.shipped`: the ``deep`` / ``deep+icp`` estimators and the shipped models;
- training (``kittiodom train``), never imported by the estimators:
  :mod:`~kittiodom.estimators.deep.train` (the loop), :mod:`~kittiodom.estimators.deep.resume`
  (the run folder and its resume checks), :mod:`~kittiodom.estimators.deep.train_common` (both
  trainers' helpers), :mod:`~kittiodom.estimators.deep.distributed` (torchrun),
  :mod:`~kittiodom.estimators.deep.augment`, :mod:`~kittiodom.estimators.deep.torch_pairs`;
- :mod:`~kittiodom.estimators.deep.ground_plane`: the road plane and ground tilt (``level``).

See ``docs/deep.md``.
"""
