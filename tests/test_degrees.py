"""Every relative degree through `fit`: the chain of integrators for every (r_b, r_l) ∈ {1, 2, 3}².

The system is the chain x⁽ⁿ⁾ = u of order n = max(r_b, r_l) with σ > 0 on the last state
(`hdsc_torch.systems.ChainOfIntegrators`). A function of the coordinate x_k alone has relative degree n − k,
so the barrier and the Lyapunov function sit on

    h(x)   = 1 − x_{n−r_b}²                 (relative degree r_b),
    V_0(x) = ½ (x_{n−r_l} − 0.5)²           (relative degree r_l).

At rest at the origin every level below the rows is > 0 for the configured gains (ψ_0 = 1, χ_1 = d, and
each higher level is α_i of the one below: the drift vanishes there and Σ acts only on x_{n−1}, on which no
level below the top depends), so x0 = 0 is admissible at every (r_b, r_l). It is also a state where the
barrier's row has no control authority (b ∝ ∂h/∂x_{n−r_b} = 0): the towers check their relative degree on
probe states when they are built, so x0 = 0 is no relative-degree error (a check on x0 alone raised "b ≡ 0
at all 1 states" for every r_b).

Each case is a two-step fit through the Python API (`SafetyLearner`, `EpisodeData`, `pl.Trainer.fit`) over
a horizon of 20 periods, ending with an exported layer: `SafetyLayer.save` → `load_safety_layer` gives the
same u as the trained layer at the same states, and the same learned gains.
"""

import itertools
import warnings

import pytest
import pytorch_lightning as pl
import torch

from hdsc_torch import load_safety_layer
from hdsc_torch.training import EpisodeData, SafetyLearner

D = torch.float64
DEGREES = list(itertools.product([1, 2, 3], [1, 2, 3]))


def chain_model(r_b: int, r_l: int) -> dict:
    """The `model` section of the (r_b, r_l) chain: the barrier on x_{n−r_b}, V_0 on x_{n−r_l}."""
    n = max(r_b, r_l)
    k_b, k_l = n - r_b, n - r_l
    lyapunov = {
        "function": {"class": "QuadraticLyapunov", "kwargs": {"goal": [0.5], "dims": [k_l], "weight": 0.5}},
        "relative_degree": r_l,
        "d": 0.0 if r_l == 1 else 0.01,
    }
    if r_l > 1:
        lyapunov.update(upsilon=[1.0] * (r_l - 1), beta=[1.0] * (r_l - 1))
    return {
        "layer": {
            "system": {"class": "ChainOfIntegrators", "kwargs": {"order": n, "sigma": 0.1}},
            "barriers": [
                {
                    "function": {
                        "class": "Ball",
                        "kwargs": {"center": [0.0], "radius": 1.0, "dims": [k_b], "safe": "inside"},
                    },
                    "relative_degree": r_b,
                    "gamma": [0.5] * r_b,
                    "alpha": [2.0] * r_b,
                }
            ],
            "lyapunov": lyapunov,
            "Q": [1.0],
            "p": 10.0,
            "u_lo": [-2.0],
            "u_hi": [2.0],
        },
        "task": {"target": [0.5], "dims": [k_l], "tolerance": 0.1},
        "x0": [0.0] * n,
        "x0_spread": [0.02] * n,
        "T": 0.2,
        "dt": 0.01,
        "lr": 0.01,
    }


@pytest.mark.parametrize(("r_b", "r_l"), DEGREES, ids=[f"rb{b}-rl{c}" for b, c in DEGREES])
def test_chain_fit_exports_a_layer_at_every_relative_degree(r_b, r_l, tmp_path):
    pl.seed_everything(0, verbose=False)
    learner = SafetyLearner(**chain_model(r_b, r_l))
    layer = learner.layer
    assert layer.barriers[0].relative_degree == r_b and layer.lyapunov.relative_degree == r_l
    before = {k: v.detach().clone() for k, v in layer.state_dict().items()}
    data = EpisodeData(batch_size=2, train_episodes=4, val_episodes=2, test_episodes=2, eval_batch_size=2)
    trainer = pl.Trainer(
        max_steps=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
        accelerator="cpu",
        devices=1,
        default_root_dir=tmp_path,
    )
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", ".*does not have many workers.*")
        trainer.fit(learner, datamodule=data)
    assert trainer.global_step == 2
    after = layer.state_dict()
    for name, value in after.items():
        assert bool(torch.isfinite(value).all()), name
    # the fit trained: some gain received a gradient and moved
    moved = [k for k in after if not torch.equal(after[k], before[k])]
    assert moved, "no parameter changed in two training steps"

    path = tmp_path / "layer.pt"
    layer.save(path)
    loaded = load_safety_layer(path)
    for name, value in after.items():
        torch.testing.assert_close(loaded.state_dict()[name], value, rtol=0.0, atol=0.0)
    n = max(r_b, r_l)
    g = torch.Generator().manual_seed(r_b * 10 + r_l)
    x = 0.05 + 0.01 * torch.randn(16, n, generator=g, dtype=D)  # near x0: inside the barrier's domain
    with torch.no_grad():
        ours, theirs = layer.solve(x), loaded.solve(x)
    assert bool(ours.barrier_in_domain.all()) and bool(ours.lyapunov_in_domain.any())
    torch.testing.assert_close(theirs.u, ours.u, rtol=0.0, atol=0.0)
    assert torch.equal(theirs.feasible, ours.feasible) and torch.equal(theirs.in_domain, ours.in_domain)


@pytest.mark.parametrize("r_b", [1, 2, 3])
def test_a_wrong_declared_relative_degree_stops_the_learner_with_a_relative_degree_error(r_b):
    """Declared one higher than the chain gives, the barrier is refused while the learner is built, with
    the error class and a message that say it is the relative degree (not the domain of x0)."""
    from hdsc_torch.towers import RelativeDegreeError

    model = chain_model(r_b, 2)
    model["layer"]["barriers"][0].update(
        relative_degree=r_b + 1, gamma=[0.5] * (r_b + 1), alpha=[2.0] * (r_b + 1)
    )
    with pytest.raises(RelativeDegreeError) as caught:
        SafetyLearner(**model)
    err = caught.value
    assert (err.kind, err.declared, err.found, err.level) == ("barrier", r_b + 1, r_b, f"psi_{r_b - 1}")
    assert str(err).startswith("relative degree: barrier tower of h (Ball): ")
    assert "domain" not in str(err)
