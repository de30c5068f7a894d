"""``fast_init``, the faster ``__init__`` of the frozen dataclasses built at every control
step: defined in ``linearize.records`` (whose records use it too), used from here by
``sqp_formation``'s records."""

from linearize.records import fast_init

__all__ = ["fast_init"]
