"""The paper's temporal model (Section 4.3): an LSTM over the frozen registration model's features.

- :mod:`~kittiodom.estimators.deep.temporal.config`: the model and training configurations.
- :mod:`~kittiodom.estimators.deep.temporal.model`: the network (feature-level front, FC 64, FC 128,
  two bidirectional softsign LSTM layers, FC 64, two heads).
- :mod:`~kittiodom.estimators.deep.temporal.features`: the frozen base, its PREF / POSF / FCLF
  features, their cache, and the windows of consecutive pairs.
- :mod:`~kittiodom.estimators.deep.temporal.train`: ``kittiodom train-temporal``.
- :mod:`~kittiodom.estimators.deep.temporal.saved`: loading a trained temporal model (inference).
- :mod:`~kittiodom.estimators.deep.temporal.estimator`: the online ``deep-temporal`` estimator.

The choices the paper leaves open are listed in ``docs/temporal.md``.
"""
