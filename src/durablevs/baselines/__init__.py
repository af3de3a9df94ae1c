"""Baselines of the paper: neural networks joints -> pixels (``baselines.nn``; importing this package registers
their model-file kind ``"nn"`` with ``io.model_file``)."""

from durablevs.baselines import nn  # noqa: F401  (registers the "nn" model kind)
