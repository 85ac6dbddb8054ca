"""Every validation error of systems, class-K functions and towers, raised by feeding the bad input."""

import math

import pytest
import torch
from systems_for_tests import OffSpanNoise3

from hdsc_torch import BarrierTower, LyapunovTower, infinitesimal_generator
from hdsc_torch.classk import ClassK, Cubic, Linear
from hdsc_torch.systems import ChainOfIntegrators, ControlAffineSDE, ElasticTwoLink, Unicycle

D = torch.float64


def car_h(x):
    return (x[:, 0] - 3.0) ** 2 + (x[:, 1] - 2.5) ** 2 - 0.6**2


def car_x(*rows):
    return torch.tensor(rows or [[0.0, 0.0, 0.0, 1.0]], dtype=D)


class Broken(OffSpanNoise3):
    def __init__(self, which: str = "f", how: str = "shape"):
        super().__init__()
        self.which, self.how = which, how

    def _break(self, name, value):
        if name != self.which:
            return value
        return value[:, :-1] if self.how == "shape" else value.float()

    def f(self, x):
        return self._break("f", super().f(x))

    def G(self, x):
        return self._break("G", super().G(x))

    def diffusion(self, x):
        return self._break("diffusion", super().diffusion(x))


@pytest.mark.parametrize("which", ["f", "G", "diffusion"])
@pytest.mark.parametrize("how", ["shape", "dtype"])
def test_wrong_system_outputs_are_named(which, how):
    tower = BarrierTower(Broken(which, how), lambda x: 1 - x[:, 0] ** 2, 3)
    with pytest.raises(ValueError, match=rf"Broken\.{which}\(x\) must return (shape|dtype)"):
        tower.constraint(torch.zeros(2, 3, dtype=D))


def test_wrong_h_shape_and_dtype():
    with pytest.raises(ValueError, match=r"h\(x\) must return a tensor of shape \(1,\), got \(1, 1\)"):
        BarrierTower(Unicycle(), lambda x: car_h(x)[:, None], 2).constraint(car_x())
    with pytest.raises(ValueError, match=r"h\(x\) must return dtype torch.float64"):
        BarrierTower(Unicycle(), lambda x: car_h(x).float(), 2).constraint(car_x())
    with pytest.raises(ValueError, match=r"V\(x\) must return a tensor of shape"):
        LyapunovTower(Unicycle(), lambda x: x.sum(), 2, d=100.0).constraint(car_x())
    with pytest.raises(ValueError, match="h must be a callable"):
        BarrierTower(Unicycle(), 3.0, 2)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nan_or_inf_state(bad):
    tower = BarrierTower(Unicycle(), car_h, 2)
    with pytest.raises(ValueError, match=r"x must be finite, got NaN or Inf in samples \[1\]"):
        tower.constraint(car_x([0.0, 0.0, 0.0, 1.0], [bad, 0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match="NaN or Inf"):
        infinitesimal_generator(car_h, Unicycle(), car_x([bad, 0.0, 0.0, 1.0]))


def test_wrong_state_shape_and_dtype():
    tower = BarrierTower(Unicycle(), car_h, 2)
    with pytest.raises(ValueError, match=r"x must have shape \(B, 4\), got \(4,\)"):
        tower.constraint(torch.zeros(4, dtype=D))
    with pytest.raises(ValueError, match="floating-point"):
        tower.constraint(torch.zeros(1, 4, dtype=torch.long))


def test_state_inside_obstacle_names_level_0():
    tower = BarrierTower(Unicycle(), car_h, 2)
    with pytest.raises(
        ValueError,
        match=r"x must lie in the tower's domain, got psi_0\(x\) = -0\.36, not > 0, at sample 1 \(1 of 2",
    ):
        tower.constraint(car_x([0.0, 0.0, 0.0, 1.0], [3.0, 2.5, 0.0, 1.0]))


def test_state_outside_upper_level_names_it():
    # just outside the obstacle, driving fast straight at it: ψ_0 > 0 but ψ_1 < 0
    tower = BarrierTower(Unicycle(), car_h, 2)
    x = car_x([3.0, 1.85, 0.0, 5.0])
    assert float(tower.evaluate_checked(x).levels[0, 0].detach()) > 0
    with pytest.raises(ValueError, match=r"psi_1\(x\) = -[0-9.e+]+, not > 0, at sample 0"):
        tower.levels(x)


def test_lyapunov_state_outside_first_level():
    V = lambda x: 0.5 * ((x[:, 0] - 4) ** 2 + (x[:, 1] - 4) ** 2)  # noqa: E731
    with pytest.raises(ValueError, match=r"chi_1\(x\) = .*, not > 0"):
        LyapunovTower(Unicycle(), V, 2, d=-10.0).constraint(car_x())


def test_declared_relative_degree_too_low_means_b_identically_zero():
    with pytest.raises(
        ValueError, match=r"relative_degree=1 contradicts the system: the top row must depend on u, got b ≡ 0"
    ):
        BarrierTower(Unicycle(), car_h, 1).constraint(car_x([0.0, 0.0, 0.3, 1.0], [1.0, 0.0, 0.2, 0.5]))
    with pytest.raises(
        ValueError, match="relative_degree=3 contradicts the system: the top row must depend on u, got b ≡ 0"
    ):
        BarrierTower(ElasticTwoLink(), lambda x: math.pi**2 - x[:, 0] ** 2, 3).constraint(
            torch.full((2, 8), 0.1, dtype=D)
        )


def test_declared_relative_degree_too_high_means_lower_level_actuated():
    with pytest.raises(ValueError, match=r"relative_degree=3 contradicts the system: ∇psi_1·G must vanish"):
        BarrierTower(Unicycle(), car_h, 3).constraint(car_x([0.0, 0.0, 0.3, 1.0]))
    V = lambda x: 0.5 * x[:, 3] ** 2  # noqa: E731   (relative degree 1 in v)
    with pytest.raises(ValueError, match=r"relative_degree=2 contradicts the system: ∇V_0·G must vanish"):
        LyapunovTower(Unicycle(), V, 2, d=100.0).constraint(car_x())


def test_check_relative_degree_explicitly():
    tower = BarrierTower(ChainOfIntegrators(3), lambda x: 1 - x[:, 0] ** 2, 3)
    tower.check_relative_degree(torch.full((4, 3), 0.1, dtype=D))
    with pytest.raises(ValueError, match="relative_degree=2"):
        BarrierTower(ChainOfIntegrators(3), lambda x: 1 - x[:, 0] ** 2, 2).check_relative_degree(
            torch.full((4, 3), 0.1, dtype=D)
        )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"gamma": [1.0, -1.0]}, r"gamma\[1\] must be a finite float > 0, got -1.0"),
        ({"gamma": [1.0, 0.0]}, r"gamma\[1\] must be a finite float > 0, got 0.0"),
        ({"gamma": [1.0, math.nan]}, r"gamma\[1\] must be a finite float > 0, got nan"),
        ({"gamma": [1.0]}, "gamma must have 2 entries"),
        ({"alpha": [1.0, 0.0]}, r"alpha\[1\]: Linear: gain k must be a finite float > 0, got 0.0"),
        ({"alpha": [1.0, -2.0]}, r"alpha\[1\]: Linear: gain k must be a finite float > 0"),
        ({"alpha": [1.0, 2.0, 3.0]}, "alpha must have 2 entries"),
        ({"alpha": [1.0, "fast"]}, r"alpha\[1\] must be a ClassK module or a float gain > 0, got str"),
    ],
)
def test_non_positive_or_malformed_barrier_gains(kwargs, message):
    with pytest.raises(ValueError, match=message):
        BarrierTower(Unicycle(), car_h, 2, **kwargs)


def test_non_positive_lyapunov_gains_and_bad_margin():
    V = lambda x: x[:, 0] ** 2  # noqa: E731
    with pytest.raises(ValueError, match=r"upsilon\[0\] must be a finite float > 0"):
        LyapunovTower(Unicycle(), V, 2, upsilon=[-1.0])
    with pytest.raises(ValueError, match=r"beta\[0\]: Linear: gain k must be"):
        LyapunovTower(Unicycle(), V, 2, beta=[0.0])
    with pytest.raises(ValueError, match="d must be a finite float"):
        LyapunovTower(Unicycle(), V, 2, d=math.inf)
    with pytest.raises(ValueError, match="decay must be a finite float >= 0"):
        LyapunovTower(Unicycle(), V, 2, decay=-0.1)


@pytest.mark.parametrize("r", [0, -1, 1.5, True])
def test_bad_relative_degree(r):
    with pytest.raises(ValueError, match="relative_degree must be an int >= 1"):
        BarrierTower(Unicycle(), car_h, r)


def test_class_k_validation():
    with pytest.raises(ValueError, match="Cubic: gain c must be a finite float > 0, got -0.1"):
        Cubic(1.0, -0.1)
    with pytest.raises(ValueError, match="Linear: gain k must be a finite float > 0, got 0.0"):
        Linear(0.0)

    class Offset(ClassK):
        gain_names = ("k",)

        def __init__(self):
            super().__init__(k=1.0)

        @staticmethod
        def formula(s, *, k):
            return k * s + 1.0

    class Decreasing(ClassK):
        gain_names = ("k",)

        def __init__(self):
            super().__init__(k=1.0)

        @staticmethod
        def formula(s, *, k):
            return k * s - s**2

    with pytest.raises(ValueError, match=r"Offset: α\(0\) must be 0, got 1"):
        Offset()
    with pytest.raises(ValueError, match="Decreasing: α must be strictly increasing"):
        Decreasing()


@pytest.mark.parametrize("missing", ["f", "G", "diffusion"])
def test_a_system_without_one_of_its_three_hooks_cannot_be_instantiated(missing):
    hooks = {
        "f": lambda self, x: x,
        "G": lambda self, x: x[:, :, None],
        "diffusion": lambda self, x: x[:, :, None],
    }
    del hooks[missing]
    Incomplete = type(
        "Incomplete", (ControlAffineSDE,), {"state_dim": 2, "control_dim": 1, "noise_dim": 1, **hooks}
    )
    with pytest.raises(TypeError, match=rf"Can't instantiate abstract class Incomplete.*\b{missing}\b"):
        Incomplete()
    complete = type(
        "Complete", (Incomplete,), {missing: lambda self, x: x if missing == "f" else x[:, :, None]}
    )
    assert complete().dynamics(torch.zeros(3, 2, dtype=D))[0].shape == (3, 2)


def test_system_declaration_errors():
    class NoDims(ControlAffineSDE):
        def f(self, x):
            return x

        def G(self, x):
            return x[:, :, None]

        def diffusion(self, x):
            return x[:, :, None]

    with pytest.raises(ValueError, match="NoDims.state_dim must be a positive int"):
        NoDims()
    with pytest.raises(ValueError, match="u_lo must have control_dim=2 entries, got 1"):
        Unicycle(u_lo=(1.0,))
    with pytest.raises(ValueError, match="u_lo must be < u_hi"):
        Unicycle(u_lo=(1.0, 1.0), u_hi=(0.0, 2.0))
    with pytest.raises(ValueError, match="order must be an int in 1 … 8, got 9"):
        ChainOfIntegrators(9)
    with pytest.raises(ValueError, match="sigma must be >= 0"):
        Unicycle(sigma=-0.1)
    with pytest.raises(ValueError, match="J1 must be > 0"):
        ElasticTwoLink(J1=0.0)
    with pytest.raises(ValueError, match="system must be a ControlAffineSDE"):
        BarrierTower(object(), car_h, 2)
