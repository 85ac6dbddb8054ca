"""Settings shared by the package's compiled programs (the closed-loop period, `hdsc_torch.sim`, and the
exact QP, `hdsc_torch.qp._compiled`)."""

from __future__ import annotations

import torch

#: Programs dynamo keeps per compiled function: every batch shape, gradient mode, layer (the period) or row
#: structure (the QP) is one more, and dynamo's default of 8 would fall back to recompiling.
PROGRAMS_PER_FUNCTION = 64


def allow_programs_per_function(limit: int = PROGRAMS_PER_FUNCTION) -> None:
    """Raise dynamo's limit of programs per code object to `limit` (never lower it)."""
    config = torch._dynamo.config
    for name in ("recompile_limit", "cache_size_limit"):  # the name changed across torch releases
        if hasattr(config, name) and getattr(config, name) < limit:
            setattr(config, name, limit)
