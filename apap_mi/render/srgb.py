"""The sRGB transfer function (IEC 61966-2-1), one definition for numpy arrays and torch tensors.

    encode  y = 12.92 x                    for x <= 0.0031308
            y = 1.055 x^(1/2.4) - 0.055    otherwise
    decode  x = y / 12.92                  for y <= 0.04045
            x = ((y + 0.055) / 1.055)^2.4  otherwise

Both clip their input to [0, 1] first. A torch tensor in gives a torch tensor out (differentiable, on its
device and dtype); anything else is read as a float64 numpy array. torch is not imported here, so the
command line can use these without loading it.
"""

from __future__ import annotations

import sys

import numpy as np

LINEAR_BREAK = 0.0031308
"""Largest linear value on the straight segment of the encoding."""
ENCODED_BREAK = 0.04045
"""Largest encoded value on the straight segment (12.92 * LINEAR_BREAK, rounded as the standard has it)."""
SLOPE = 12.92
"""Slope of the straight segment."""
OFFSET = 0.055
"""a of the power segment: y = (1 + a) x^(1/gamma) - a."""
GAMMA = 2.4
"""Exponent of the power segment."""


def _array_and_where(x):
    """``x`` as it is if a torch tensor, else as a float64 numpy array; with the matching ``where``."""
    torch = sys.modules.get("torch")  # a tensor can only exist once torch is imported
    if torch is not None and isinstance(x, torch.Tensor):
        return x, torch.where
    return np.asarray(x, dtype=np.float64), np.where


def linear_to_srgb(x):
    """Encode linear values ``x`` (any shape) to sRGB display values in [0, 1].

    The power branch is evaluated at max(x, LINEAR_BREAK), so a tensor's gradient stays finite where the
    straight segment is the one selected (the selected values are unchanged).
    """
    x, where = _array_and_where(x)
    x = x.clip(0.0, 1.0)
    return where(x <= LINEAR_BREAK, SLOPE * x, (1.0 + OFFSET) * x.clip(min=LINEAR_BREAK) ** (1.0 / GAMMA) - OFFSET)


def srgb_to_linear(y):
    """Decode sRGB display values ``y`` (any shape) to linear values in [0, 1] (the inverse of :func:`linear_to_srgb`)."""
    y, where = _array_and_where(y)
    y = y.clip(0.0, 1.0)
    return where(y <= ENCODED_BREAK, y / SLOPE, ((y.clip(min=ENCODED_BREAK) + OFFSET) / (1.0 + OFFSET)) ** GAMMA)
