"""The one place a Python gtsam.CustomFactor is made.

Every callback crosses into Python and receives the whole linearization
point (a copy, in the 4.3 wheel): its cost grows with the variables the
backend holds. The counter lets the bench report callbacks per update.
"""

from __future__ import annotations

import gtsam

CALLS = [0]   # callbacks made so far in this process


def custom_factor(noise, keys, error_fn) -> gtsam.CustomFactor:
    def counted(this, values, jacobians):
        CALLS[0] += 1
        return error_fn(this, values, jacobians)
    return gtsam.CustomFactor(noise, list(keys), counted)


def callbacks() -> int:
    return CALLS[0]
