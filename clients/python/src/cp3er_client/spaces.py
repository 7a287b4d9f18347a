"""Gymnasium spaces from the server's TensorSpecs."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from .client import pb


def _bounds(values: Any, shape: tuple[int, ...], default: float, inward: float) -> np.ndarray:
    """Per-element float32 bounds; float32 rounding is moved inward so that every value in the
    Box is also within the server's (float64) bounds."""
    if len(values) == 0:
        return np.full(shape, default, dtype=np.float32)
    exact = np.asarray(values, dtype=np.float64).reshape(shape)
    rounded = exact.astype(np.float32)
    outside = rounded < exact if inward > 0 else rounded > exact
    rounded[outside] = np.nextafter(rounded[outside], np.float32(inward))
    return rounded


def box(spec: Any) -> spaces.Box:
    """The Box of one TensorSpec (uint8 pixels in [0, 255], float32 with its bounds)."""
    shape = tuple(int(d) for d in spec.shape)
    if spec.dtype == pb.DTYPE_UINT8:
        low = np.asarray(spec.minimum, dtype=np.float64) if len(spec.minimum) else 0
        high = np.asarray(spec.maximum, dtype=np.float64) if len(spec.maximum) else 255
        return spaces.Box(
            low=np.broadcast_to(np.ceil(low), shape).astype(np.uint8),
            high=np.broadcast_to(np.floor(high), shape).astype(np.uint8),
            shape=shape,
            dtype=np.uint8,
        )
    if spec.dtype == pb.DTYPE_FLOAT32:
        low = _bounds(spec.minimum, shape, -np.inf, np.inf)
        high = _bounds(spec.maximum, shape, np.inf, -np.inf)
        return spaces.Box(low=low, high=high, shape=shape, dtype=np.float32)
    raise ValueError(f"spec {spec.name!r} has an unsupported dtype {spec.dtype}")


def action_space(spec: Any) -> spaces.Space[Any]:
    """The Gymnasium space of an action TensorSpec: ``Discrete(n, start)`` for an int64 scalar
    (bounds [start, start + n - 1]), ``MultiDiscrete(nvec, start)`` for an int64 array
    (per-element bounds [start[i], start[i] + nvec[i] - 1]), the Box of :func:`box` for
    float32."""
    if spec.dtype != pb.DTYPE_INT64:
        return box(spec)
    shape = tuple(int(d) for d in spec.shape)
    size = int(np.prod(shape, dtype=np.int64))
    if len(spec.minimum) != size or len(spec.maximum) != size:
        raise ValueError(
            f"spec {spec.name!r}: an int64 action spec needs {size} minimum and maximum values, "
            f"got {len(spec.minimum)} and {len(spec.maximum)}"
        )
    low = np.asarray(spec.minimum, dtype=np.float64).astype(np.int64).reshape(shape)
    high = np.asarray(spec.maximum, dtype=np.float64).astype(np.int64).reshape(shape)
    if (high < low).any():
        raise ValueError(f"spec {spec.name!r}: maximum below minimum in {spec}")
    if shape == ():
        return spaces.Discrete(int(high - low + 1), start=int(low))
    return spaces.MultiDiscrete(high - low + 1, dtype=np.int64, start=low)


def observation_space(specs: dict[str, Any], names: tuple[str, ...]) -> spaces.Space[Any]:
    """One Box for a single observation, a Dict of Boxes when both pixels and state are asked."""
    if len(names) == 1:
        return box(specs[names[0]])
    return spaces.Dict({name: box(specs[name]) for name in names})
