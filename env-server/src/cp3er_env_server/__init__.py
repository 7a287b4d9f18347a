"""cp3er environment server: DeepMind Control, Meta-World and Gymnasium over gRPC.

The contract is `proto/cp3er/env/v1/env.proto` at the repository root.
"""

__version__ = "0.1.0"
