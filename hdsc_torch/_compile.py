"""Settings shared by the package's compiled programs (the closed-loop period, `hdsc_torch.sim`, and the
exact QP, `hdsc_torch.qp._compiled`)."""

from __future__ import annotations

import warnings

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


def silence_torch_deprecation() -> None:
    """torch 2.13's inductor calls its own deprecated `torch._prims_common.check` while it lowers these
    programs and warns the user about it (a FutureWarning in the middle of a fit's progress bar or a
    user's solve); the warning is torch's to fix, not the user's, so that one message is silenced."""
    warnings.filterwarnings(
        "ignore", message=r"`torch\._prims_common\.check` is deprecated", category=FutureWarning
    )
