"""Doctest settings for the package (doctests run with ``pytest``)."""

import torch

torch.set_num_threads(1)
