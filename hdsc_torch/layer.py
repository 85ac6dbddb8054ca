"""The safety layer: barrier and Lyapunov towers feeding one differentiable QP (DESIGN section 2.5).

For a state x and a reference control u_ref (zero by default: the paper's problem), the layer returns

    u*(x) = argmin_{u, δ}  ½ (u − u_ref)ᵀ Q (u − u_ref) + ½ p δ²
            s.t.           a_k(x) + b_k(x)ᵀ u ≥ 0        k = 1 … K   (hard: one row per barrier tower)
                           c(x) + e(x)ᵀ u + δ ≥ 0                     (the relaxed Lyapunov row, if any)
                           u_lo ≤ u ≤ u_hi,

differentiable with respect to x, u_ref and every learnable parameter of the towers. With u_ref from
another model (a policy network) the layer is a safety filter.

**Infeasibility.** When the hard rows and the box cannot hold together, no QP has a meaningful answer. The
layer reports it per sample (``feasible = False``, never NaN) and, by ``mode``:

* ``"elastic"`` (default): those samples are solved again with every barrier row softened by its own
  slack s_k, ``(a_k + b_kᵀu)/‖(a_k, b_k)‖ + s_k ≥ 0``, penalised by ``½ ρ Σ s_k²`` with
  ρ = ``elastic_weight`` × max diag Q (large);
  the returned ``barrier_violation`` (B, K) = max(0, −(a_k + b_kᵀu)) says by how much each row is broken
  and is what training penalises. A sample with ``feasible = False`` is never a safe control.
* ``"strict"``: raise :class:`InfeasibleQPError` naming the sample indices.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from torch import nn

from hdsc_torch import qp
from hdsc_torch.systems.base import ControlAffineSDE, build_system
from hdsc_torch.towers import BarrierTower, LyapunovTower, build_tower

FILE_FORMAT = "hdsc_torch.SafetyLayer"
#: The δ weight p s² (in the scaled variable δ̂, see ``_solve_qp``) is capped at this multiple of the largest
#: control weight. Past it the QP is lexicographic in effect (minimise δ first) and the active-set solver's
#: tolerances are exhausted: measured, the exact backend (and quadprog) lose the solution at a ratio of 2e11
#: but not at 1e8, where the control differs from the uncapped optimum by the fraction 1e−8 of the trade-off.
_MAX_WEIGHT_RATIO = 1e8
FILE_VERSION = 1


class InfeasibleQPError(ValueError):
    """The hard barrier rows and the control box cannot hold together (``mode="strict"``)."""

    def __init__(self, indices: list[int], total: int):
        self.indices = indices
        super().__init__(
            f"safety QP infeasible for {len(indices)} of {total} samples (indices {indices[:20]}"
            f"{' …' if len(indices) > 20 else ''}): the barrier rows cannot hold within the control bounds"
        )


@dataclass
class SafetyResult:
    """One solve of the safety layer for B states, K barriers, m controls.

    Attributes:
        u: (B, m) the control (the elastic solution where ``feasible`` is False, in ``mode="elastic"``).
        delta: (B,) the Lyapunov slack δ (zeros without a Lyapunov tower).
        feasible: (B,) bool, True where the hard problem has a solution and the state is in every tower's
            domain (all levels > 0).
        in_domain: (B,) bool, True where all tower levels are > 0 (their rows are meaningful).
        barrier_violation: (B, K) max(0, −(a_k + b_kᵀu)); zero on feasible samples up to solver tolerance.
        a: (B, K), b: (B, K, m) the barrier rows; c: (B,), e: (B, m) the Lyapunov row (None without one).
    """

    u: torch.Tensor
    delta: torch.Tensor
    feasible: torch.Tensor
    in_domain: torch.Tensor
    barrier_violation: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    c: torch.Tensor | None
    e: torch.Tensor | None


class SafetyLayer(nn.Module):
    """Barrier towers (hard rows) + an optional Lyapunov tower (relaxed row) + the QP, as one module.

    Args:
        system: the control-affine SDE all towers share.
        barriers: one :class:`BarrierTower` per safe set (the safe set is their intersection).
        lyapunov: a :class:`LyapunovTower` or None.
        Q: (m, m) positive-definite control weight, or (m,) its diagonal.
        p: weight of the Lyapunov slack δ (> 0).
        u_lo, u_hi: (m,) control bounds; ``None`` takes the system's (``system.u_lo``/``u_hi``), and an
            unbounded direction may be given as ±inf.
        backend: the QP backend, ``"exact"`` (default) or ``"qpth"`` (see :mod:`hdsc_torch.qp`).
        mode: ``"elastic"`` (default) or ``"strict"`` (see the module docstring).
        elastic_weight: the penalty on (row-normalised) barrier slacks in the elastic re-solve, relative
            to the largest entry of Q's diagonal.
    """

    def __init__(
        self,
        system: ControlAffineSDE,
        barriers: Sequence[BarrierTower],
        lyapunov: LyapunovTower | None = None,
        Q: Sequence[float] | torch.Tensor | float = 1.0,
        p: float = 1000.0,
        u_lo: Sequence[float] | None = None,
        u_hi: Sequence[float] | None = None,
        *,
        backend: Literal["exact", "qpth"] = "exact",
        mode: Literal["elastic", "strict"] = "elastic",
        elastic_weight: float = 1e4,
    ):
        super().__init__()
        if not isinstance(system, ControlAffineSDE):
            raise ValueError(f"system must be a ControlAffineSDE, got {type(system).__name__}")
        barriers = list(barriers)
        for i, tower in enumerate(barriers):
            if not isinstance(tower, BarrierTower):
                raise ValueError(f"barriers[{i}] must be a BarrierTower, got {type(tower).__name__}")
            if tower.system is not system:
                raise ValueError(f"barriers[{i}] was built for another system object than `system`")
        if lyapunov is not None:
            if not isinstance(lyapunov, LyapunovTower):
                raise ValueError(f"lyapunov must be a LyapunovTower or None, got {type(lyapunov).__name__}")
            if lyapunov.system is not system:
                raise ValueError("lyapunov was built for another system object than `system`")
        if not barriers and lyapunov is None:
            raise ValueError("a SafetyLayer needs at least one barrier tower or a Lyapunov tower")
        if backend not in ("exact", "qpth"):
            raise ValueError(f"backend must be 'exact' or 'qpth', got {backend!r}")
        if mode not in ("elastic", "strict"):
            raise ValueError(f"mode must be 'elastic' or 'strict', got {mode!r}")
        if not (math.isfinite(p) and p > 0):
            raise ValueError(f"p must be a finite float > 0, got {p}")
        if not (math.isfinite(elastic_weight) and elastic_weight > 0):
            raise ValueError(f"elastic_weight must be a finite float > 0, got {elastic_weight}")
        m = system.control_dim
        self.system = system
        self.barriers = nn.ModuleList(barriers)
        self.lyapunov = lyapunov
        self.register_buffer("Q", _control_weight(Q, m))
        self.p = float(p)
        lo = system.u_lo if u_lo is None else u_lo
        hi = system.u_hi if u_hi is None else u_hi
        self.register_buffer("u_lo", _bound("u_lo", lo, m, -math.inf))
        self.register_buffer("u_hi", _bound("u_hi", hi, m, math.inf))
        if bool((self.u_lo >= self.u_hi).any()):
            raise ValueError(f"u_lo must be < u_hi, got u_lo={self.u_lo.tolist()}, u_hi={self.u_hi.tolist()}")
        self.backend = backend
        self.mode = mode
        self.elastic_weight = float(elastic_weight)

    # -- the control --------------------------------------------------------------------------------
    def forward(self, x: torch.Tensor, u_ref: torch.Tensor | None = None) -> torch.Tensor:
        """The safe control u (B, m) at states ``x`` (B, n), in the dtype of ``u_ref`` (or of ``x``)."""
        return self.solve(x, u_ref).u

    def solve(
        self, x: torch.Tensor, u_ref: torch.Tensor | None = None, *, validate: bool = True
    ) -> SafetyResult:
        """Solve the safety QP at ``x`` (B, n) with reference ``u_ref`` (B, m) or None (= 0).

        With ``validate=False`` states outside a tower's domain are reported (``in_domain``) instead of
        raising; their rows are dropped (u = the box-projected u_ref, ``feasible`` False).
        """
        self.system.check_state(x)
        out_dtype = x.dtype if u_ref is None else u_ref.dtype
        B, m = x.shape[0], self.system.control_dim
        dtype = torch.float64
        if u_ref is None:
            u_ref = x.new_zeros(B, m, dtype=dtype)
        elif u_ref.shape != (B, m):
            raise ValueError(f"u_ref must have shape {(B, m)}, got {tuple(u_ref.shape)}")
        elif not bool(torch.isfinite(u_ref).all()):
            raise ValueError("u_ref contains NaN or Inf")
        u_ref = u_ref.to(dtype)

        in_domain = torch.ones(B, dtype=torch.bool, device=x.device)
        a_rows, b_rows = [], []
        for tower in self.barriers:
            ev = tower.evaluate(x, validate=validate)
            in_domain &= (ev.levels > 0).all(dim=1)
            a_rows.append(ev.a.to(dtype))
            b_rows.append(ev.b.to(dtype))
        a = torch.stack(a_rows, dim=1) if a_rows else x.new_zeros(B, 0, dtype=dtype)
        b = torch.stack(b_rows, dim=1) if b_rows else x.new_zeros(B, 0, m, dtype=dtype)
        c = e = None
        if self.lyapunov is not None:
            ev = self.lyapunov.evaluate(x, validate=validate)
            in_domain &= (ev.levels > 0).all(dim=1)
            c, e = ev.a.to(dtype), ev.b.to(dtype)
        if not bool(in_domain.all()):  # rows there are meaningless: replace them by harmless ones
            keep = in_domain[:, None]
            a, b = torch.where(keep, a, 1.0), torch.where(keep[:, :, None], b, 0.0)
            if c is not None:
                c, e = torch.where(in_domain, c, 1.0), torch.where(keep, e, 0.0)

        u, delta, feasible = self._solve_qp(a, b, c, e, u_ref, soft=False)
        feasible = feasible & in_domain
        bad = ~feasible & in_domain
        if bool(bad.any()):
            idx = torch.nonzero(bad).flatten()
            if self.mode == "strict":
                raise InfeasibleQPError(idx.tolist(), B)
            c_i = None if c is None else c[idx]
            e_i = None if e is None else e[idx]
            u_el, d_el, ok = self._solve_qp(a[idx], b[idx], c_i, e_i, u_ref[idx], soft=True)
            # the elastic problem is feasible by construction; should the solver still fail, the control
            # at least respects the actuator bounds (the sample stays flagged infeasible)
            u_el = torch.where(ok[:, None], u_el, torch.maximum(torch.minimum(u_el, self.u_hi), self.u_lo))
            u = u.index_put((idx,), u_el)
            delta = delta.index_put((idx,), d_el)
        violation = torch.relu(-(a + torch.einsum("bkm,bm->bk", b, u)))
        violation = torch.where(in_domain[:, None], violation, torch.zeros_like(violation))
        return SafetyResult(u.to(out_dtype), delta, feasible, in_domain, violation, a, b, c, e)

    def _solve_qp(self, a, b, c, e, u_ref, soft: bool):
        """Assemble ``min ½zᵀHz + qᵀz s.t. Gz ≤ h`` with z = (u, [δ], [s_1 … s_K]) and solve it."""
        B, K, m = b.shape
        dtype, device = u_ref.dtype, u_ref.device
        n_delta = 1 if c is not None else 0
        n_slack = K if soft else 0
        n = m + n_delta + n_slack
        H = torch.zeros(n, n, dtype=dtype, device=device)
        H[:m, :m] = self.Q.to(dtype)  # the δ entry is set with the Lyapunov row below
        if n_slack:  # ρ relative to the control weight, so that breaking a row costs more than any control
            rho = self.elastic_weight * float(torch.diagonal(self.Q).max())
            H[m + n_delta :, m + n_delta :] = rho * torch.eye(K, dtype=dtype, device=device)
        q = torch.cat([-(u_ref @ self.Q.to(dtype)), u_ref.new_zeros(B, n - m)], dim=1)

        # Every row is scaled to unit norm first: the solution does not change, the conditioning does
        # (|b| ≈ 1e−7 next to |a| ≈ 10 on the pendulum). The scale is detached, which is exact: the solution
        # is the same for any positive scaling of a row.
        def unit(G_row: torch.Tensor, h_row: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            norm = torch.linalg.vector_norm(torch.cat([G_row, h_row[..., None]], dim=-1), dim=-1)
            norm = norm.detach().clamp_min(1e-300)
            return G_row / norm[..., None], h_row / norm

        # barrier rows: −b_kᵀu (− s_k) ≤ a_k, the slack s_k in units of the normalised row
        Gb, hb = unit(torch.cat([-b, b.new_zeros(B, K, n_delta)], dim=2), a)
        if n_slack:
            Gb = torch.cat([Gb, -torch.eye(K, dtype=dtype, device=device).expand(B, K, K)], dim=2)
        G_rows, h_rows = [Gb], [hb]
        delta_scale = None
        if c is not None:
            # Lyapunov row −eᵀu − δ ≤ c, in the variable δ̂ = δ / s with s = max(‖(e, c)‖, 1) (detached):
            # −(e/s)ᵀu − δ̂ ≤ c/s, cost ½ p s² δ̂². The same problem, but δ̂ stays O(1) where the tower's
            # values are huge (χ_1 → 0⁺ near the edge of its domain gives |c| ~ 1e5), which would otherwise
            # leave δ a coefficient of 1e−6 after row normalisation and no solver a usable tolerance.
            delta_scale = (
                torch.linalg.vector_norm(torch.cat([e, c[:, None]], dim=1), dim=1).detach().clamp_min(1.0)
            )
            Gl = torch.cat([-e / delta_scale[:, None], -torch.ones_like(c)[:, None]], dim=1)
            hl = c / delta_scale
            G_rows.append(torch.cat([Gl, e.new_zeros(B, n_slack)], dim=1)[:, None, :])
            h_rows.append(hl[:, None])
            H = H.expand(B, n, n).clone()
            H[:, m, m] = (self.p * delta_scale**2).clamp_max(
                _MAX_WEIGHT_RATIO * float(torch.diagonal(self.Q).max())
            )
        G = torch.cat(G_rows, dim=1)
        h = torch.cat(h_rows, dim=1)
        box_G, box_h = self._box_rows(B, n, dtype, device)
        G = torch.cat([G, box_G], dim=1)
        h = torch.cat([h, box_h], dim=1)
        sol = qp.solve(H, q, G, h, backend=self.backend)
        z = sol.z
        delta = z[:, m] * delta_scale if n_delta else z.new_zeros(B)
        return z[:, :m], delta, sol.feasible

    def _box_rows(self, B: int, n: int, dtype: torch.dtype, device: torch.device):
        m = self.system.control_dim
        eye = torch.eye(m, n, dtype=dtype, device=device)
        rows, rhs = [], []
        hi, lo = self.u_hi.to(dtype), self.u_lo.to(dtype)
        for i in range(m):
            if math.isfinite(float(hi[i])):
                rows.append(eye[i])
                rhs.append(hi[i])
            if math.isfinite(float(lo[i])):
                rows.append(-eye[i])
                rhs.append(-lo[i])
        if not rows:
            return torch.zeros(B, 0, n, dtype=dtype, device=device), torch.zeros(
                B, 0, dtype=dtype, device=device
            )
        return torch.stack(rows).expand(B, -1, -1), torch.stack(rhs).expand(B, -1)

    # -- persistence --------------------------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        """Plain data (no code) describing the layer; :func:`load_safety_layer` rebuilds it."""
        return {
            "system": self.system.config(),
            "barriers": [t.config() for t in self.barriers],
            "lyapunov": None if self.lyapunov is None else self.lyapunov.config(),
            "Q": self.Q.tolist(),
            "p": self.p,
            "u_lo": self.u_lo.tolist(),
            "u_hi": self.u_hi.tolist(),
            "backend": self.backend,
            "mode": self.mode,
            "elastic_weight": self.elastic_weight,
        }

    @classmethod
    def from_config(cls, config: dict[str, Any]) -> SafetyLayer:
        """Build a layer from plain data: :meth:`config` output, or the ``layer:`` section of a YAML config.

        Missing entries take the constructor's defaults; towers may be written as in :func:`build_tower`.
        """
        system = build_system(config["system"])
        barriers = [build_tower({**c, "kind": "barrier"}, system) for c in config.get("barriers", [])]
        lyap = config.get("lyapunov")
        lyapunov = None if lyap is None else build_tower({**lyap, "kind": "lyapunov"}, system)
        options = {
            k: config[k]
            for k in ("Q", "p", "u_lo", "u_hi", "backend", "mode", "elastic_weight")
            if k in config
        }
        return cls(system, barriers, lyapunov, **options)

    def save(self, path: str | os.PathLike) -> None:
        """Write the configuration and the tensors to one file, atomically (never a half-written file)."""
        payload = {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "config": self.config(),
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
        }
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                torch.save(payload, fh)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise


def load_safety_layer(path: str | os.PathLike, map_location: str | torch.device | None = None) -> SafetyLayer:
    """Rebuild a :class:`SafetyLayer` saved with :meth:`SafetyLayer.save`.

    The file is read with ``torch.load(weights_only=True)``: only tensors and plain data, no code runs.
    User-defined systems and state functions must be imported before loading (they are found by name).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no safety-layer file at {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # truncated, corrupted, or not a torch file at all
        raise ValueError(
            f"{path} is not a readable hdsc_torch safety-layer file ({type(err).__name__}: {err})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != FILE_FORMAT:
        raise ValueError(
            f"{path} is not an hdsc_torch safety-layer file (format {_get(payload, 'format')!r})"
        )
    if payload.get("version") != FILE_VERSION:
        raise ValueError(
            f"{path} has safety-layer file version {payload.get('version')!r}; this hdsc_torch reads version "
            f"{FILE_VERSION}"
        )
    try:
        layer = SafetyLayer.from_config(payload["config"])
        layer.load_state_dict(payload["state_dict"], strict=True)
    except (KeyError, TypeError, RuntimeError) as err:
        raise ValueError(f"{path}: malformed safety-layer file ({type(err).__name__}: {err})") from None
    return layer.to(map_location) if map_location is not None else layer


def _get(payload: Any, key: str) -> Any:
    return payload.get(key) if isinstance(payload, dict) else type(payload).__name__


def _control_weight(Q: Sequence[float] | torch.Tensor | float, m: int) -> torch.Tensor:
    Q = torch.as_tensor(Q, dtype=torch.float64)
    if Q.ndim == 0:
        Q = Q * torch.eye(m, dtype=torch.float64)
    elif Q.ndim == 1:
        if Q.shape[0] != m:
            raise ValueError(f"Q as a diagonal must have {m} entries (control_dim), got {Q.shape[0]}")
        Q = torch.diag(Q)
    if Q.shape != (m, m):
        raise ValueError(f"Q must be ({m}, {m}), ({m},) or a float, got shape {tuple(Q.shape)}")
    if not bool(torch.isfinite(Q).all()) or not torch.allclose(Q, Q.T):
        raise ValueError("Q must be finite and symmetric")
    if float(torch.linalg.eigvalsh(Q).min()) <= 0:
        raise ValueError(f"Q must be positive definite, got eigenvalues {torch.linalg.eigvalsh(Q).tolist()}")
    return Q


def _bound(name: str, value: Sequence[float] | None, m: int, default: float) -> torch.Tensor:
    if value is None:
        return torch.full((m,), default, dtype=torch.float64)
    t = torch.as_tensor([float(v) for v in value], dtype=torch.float64)
    if t.shape != (m,):
        raise ValueError(f"{name} must have {m} entries (control_dim), got {t.shape[0]}")
    if bool(torch.isnan(t).any()):
        raise ValueError(f"{name} contains NaN")
    return t
