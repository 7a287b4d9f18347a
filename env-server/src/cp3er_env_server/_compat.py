"""NumPy 2.4 removed aliases that the pinned simulators still call.

dm_control 1.0.28 calls `np.in1d` (quadruped and dog tasks) and Meta-World 3.1.1 names
`np.float_`; the venv's NumPy (2.4, pulled in by torch) has neither. Restore them as the aliases
NumPy itself documented (`np.isin`, `np.float64`) before either simulator is imported.
"""

import numpy as np

if not hasattr(np, "in1d"):
    np.in1d = np.isin  # type: ignore[attr-defined]
if not hasattr(np, "float_"):
    np.float_ = np.float64  # type: ignore[attr-defined]
