"""A gymnasium bridge (the optional extra `hdsc_torch[gym]`): the configured closed loops as environments,
and a safety layer as an action filter for any environment.

**Environments.** `SafetyEnv` (one copy, a `gymnasium.Env`) and `SafetyVectorEnv` (B copies stepped as one
batch, a `gymnasium.vector.VectorEnv`) are the closed loop of an `Experiment` (`make_env(config)`) with the
safety layer taken out: the agent's action is the control, held over one period,

    x_{k+1} = Integrator.step(x_k, u_k, Δt, ΔW_k),      u_k = clip(a_k, u_lo, u_hi),

with the experiment's integrator, Δt, horizon T (S = T/Δt periods), goal and episodes: episode id e fixes,
through the generator seeded by (seed, e), the initial state and the whole Brownian path (S, substeps, w)
(`Experiment.episodes`), so that an environment episode is an `Experiment` episode and
`hdsc_torch.sim.simulate` with the same controls and noise gives the same states. Each `reset` draws the
next episode id from the environment's `np_random` (seeded as gymnasium seeds: `reset(seed=s)`, and
`s + i` for copy i of a vector environment), or takes it from `options={"episode": e}`
(`{"episodes": [e_0, …]}` for a vector environment), e.g. the held-out ids `TEST_EPISODES + i` that
`Experiment.held_out` measures.

* observation: the state x (n,), dtype `dtype` (float64 by default); action: the box [u_lo, u_hi] of the
  config's layer (m,), dtype `dtype`; an action outside it is clipped.
* reward of period k, with d(x) = ‖x_I − g‖ the goal distance (`hdsc_torch.task.Goal`):

      r_k = −d(x_{k+1}) − 1[failed] · (c + 1[terminated] · (S − k − 1) · d(x_{k+1})),

  failed = some barrier h_j(x_{k+1}) ≤ 0 (a collision) or a non-finite state (diverged, the state is kept
  at its last finite value), c = `collision_penalty`. A terminated failure is charged its distance for the
  rest of the horizon, as though frozen there (which is how `simulate` keeps a violated trajectory), so
  that ending an episode early by a collision never pays; the return is −Σ_k d(x_{k+1}) − c·(#failures).
* terminated: a collision (`terminate_on_violation`, default True), a divergence (always), or the goal
  region reached (`terminate_on_goal`, default False); truncated: k + 1 = S (the horizon T).
* info: `violated` (h_j(x) ≤ 0 for some j), `diverged`, `goal_reached` (the goal region was reached at some
  period end of this episode, as `closed_loop_metrics` counts it), `at_goal` (x is in it now),
  `distance` d(x), `h` (K,) the barrier values h_j(x), `t` the time k·Δt, `episode` the episode id. A
  vector environment gives each as an array with a leading axis B and a mask `_key`, as
  `gymnasium.vector.SyncVectorEnv` would (it auto-resets in the next step, `AutoresetMode.NEXT_STEP`).

**The filter.** `SafetyFilter` (a `gymnasium.Wrapper`) and `VectorSafetyFilter` (a
`gymnasium.vector.VectorWrapper`) pass the agent's action through a safety layer: with x = state_fn(obs),

    u = SafetyLayer.solve(x, u_ref = action).u,

the environment receives u (in its action dtype, within its action space) and `info["safety"]` reports the
solve: `certified`, `feasible`, `recovery`, `lyapunov_in_domain`, `delta` δ, `barrier_margin` (K,)
min_i ψ_i per barrier tower, `h` (K,) h_k(x) at the solve state, `barrier_violation` (K,),
`u_ref` (m,) and `u` (m,) (the action given and the one sent, as float64), and `modified` (‖u − u_ref‖
above 1e−9 of the box). A layer with a Lyapunov tower also steers toward its own goal (its relaxed row), and
with `lyapunov_fallback="recover"` replaces u_ref where that tower is out of its domain: for a filter that
changes the agent's action only where a barrier requires it, use a layer without one
(`configs/car_three_obstacles_filter.yaml`) or `lyapunov_fallback: reference`.

gymnasium is imported here only: `import hdsc_torch` works without it.
"""

from __future__ import annotations

import copy
import math
import os
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

try:
    import gymnasium as gym
    from gymnasium import spaces
    from gymnasium.utils import seeding
    from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
    from gymnasium.vector.utils import batch_space
except ImportError as err:  # pragma: no cover - exercised by a subprocess test without gymnasium
    raise ImportError(
        "hdsc_torch.gym needs gymnasium >= 1.0: pip install 'hdsc_torch[gym]' "
        "(or pip install 'gymnasium>=1.0')"
    ) from err

from hdsc_torch.experiment import Experiment, load_config
from hdsc_torch.layer import SafetyLayer, load_safety_layer

__all__ = [
    "SafetyEnv",
    "SafetyFilter",
    "SafetyVectorEnv",
    "VectorSafetyFilter",
    "filter_actions",
    "make_env",
]

Config = str | os.PathLike | dict[str, Any] | Experiment
StateFn = Callable[[Any], "np.ndarray | torch.Tensor"]

#: episode ids are drawn uniformly from 0 … 2⁶² − 1 (far below the held-out ids `TEST_EPISODES` = 2⁴¹ only
#: with probability 2⁻²¹)
_ID_RANGE = 1 << 62
#: `info["safety"]["modified"]`: ‖u − u_ref‖ > this fraction of the box's scale
_MODIFIED_RTOL = 1e-9


def make_env(config: Config, num_envs: int | None = None, **kwargs: Any) -> SafetyEnv | SafetyVectorEnv:
    """The closed loop of `config` (a YAML path, a config dict with a `model` section, or an `Experiment`)
    as a gymnasium environment: `SafetyEnv` for `num_envs=None`, else `SafetyVectorEnv` of `num_envs`
    copies. `kwargs` go to the environment (`spread`, `T`, `terminate_on_violation`, …)."""
    if num_envs is None:
        return SafetyEnv(config, **kwargs)
    return SafetyVectorEnv(config, num_envs, **kwargs)


def _experiment(config: Config, T: float | None) -> Experiment:
    """The `Experiment` of `config`, over the horizon T when given (a copy: a shared one is left alone)."""
    if isinstance(config, Experiment):
        experiment = config
    else:
        if isinstance(config, str | os.PathLike):
            config = load_config(config)
        if not isinstance(config, dict):
            raise ValueError(
                f"config must be a path, a config dict or an Experiment, got {type(config).__name__}"
            )
        experiment = Experiment.from_config(config)
    if T is not None and float(T) != experiment.T:
        experiment = copy.copy(experiment)  # T and periods are plain attributes: the original keeps its own
        experiment.set_horizon(T)
    return experiment


class _Episodes:
    """B episodes of an experiment's closed loop without its controller, as torch tensors (float64).

    State: x (B, n), the period counter k (B,), the episode ids (B,), `reached` (B,) and `diverged` (B,)
    flags, and each row's Brownian path (S, B, substeps, w), drawn at its reset.
    """

    def __init__(
        self,
        experiment: Experiment,
        batch: int,
        *,
        spread: bool,
        terminate_on_violation: bool,
        terminate_on_goal: bool,
        collision_penalty: float,
    ):
        for name, value in (
            ("spread", spread),
            ("terminate_on_violation", terminate_on_violation),
            ("terminate_on_goal", terminate_on_goal),
        ):
            if not isinstance(value, bool):
                raise ValueError(f"{name} must be True or False, got {value!r}")
        if (
            isinstance(collision_penalty, bool)
            or not isinstance(collision_penalty, int | float)
            or not (math.isfinite(collision_penalty) and collision_penalty >= 0)
        ):
            raise ValueError(f"collision_penalty must be a finite float >= 0, got {collision_penalty!r}")
        self.experiment = experiment
        self.system = experiment.layer.system
        self.goal = experiment.goal
        self.barriers = [t.function for t in experiment.layer.barriers]
        self.spread = spread
        self.terminate_on_violation = terminate_on_violation
        self.terminate_on_goal = terminate_on_goal
        self.collision_penalty = float(collision_penalty)
        self.B = batch
        self.periods = experiment.periods
        self.u_lo = experiment.layer.u_lo.detach().cpu().to(torch.float64)
        self.u_hi = experiment.layer.u_hi.detach().cpu().to(torch.float64)
        n, f64 = self.system.state_dim, torch.float64
        self.x = torch.zeros(batch, n, dtype=f64)
        self.k = torch.zeros(batch, dtype=torch.int64)
        self.ids = torch.zeros(batch, dtype=torch.int64)
        self.reached = torch.zeros(batch, dtype=torch.bool)
        self.diverged = torch.zeros(batch, dtype=torch.bool)
        sub, w = experiment.integrator.substeps, self.system.noise_dim
        self.noise = torch.zeros(self.periods, batch, sub, w, dtype=f64)

    def reset(self, rows: Sequence[int], ids: Sequence[int]) -> None:
        """Start episodes `ids` in rows `rows`: x0 (perturbed by ±x0_spread with `spread`) and their noise."""
        if not len(rows):
            return
        r = torch.as_tensor(list(rows), dtype=torch.int64)
        e = torch.as_tensor([int(i) for i in ids], dtype=torch.int64)
        x0, noise = self.experiment.episodes(e, spread=self.spread)
        x0, noise = x0.detach().cpu().to(torch.float64), noise.detach().cpu().to(torch.float64)
        self.x = self.x.index_copy(0, r, x0)  # out of place: observations handed out stay as they were
        self.noise[:, r] = noise
        self.k[r] = 0
        self.ids[r] = e
        self.reached[r] = self.goal.reached(x0)
        self.diverged[r] = False

    def clip(self, action: Any) -> torch.Tensor:
        """An action (B, m) of any real dtype as float64 controls within the box; ValueError if not finite."""
        m = self.system.control_dim
        a = np.asarray(action, dtype=np.float64)
        if a.size != self.B * m:
            raise ValueError(f"action must have {self.B * m} entries ({self.B} × {m}), got shape {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"action must be finite, got {a.tolist()}")
        u = torch.from_numpy(a.reshape(self.B, m).copy())
        return torch.maximum(torch.minimum(u, self.u_hi), self.u_lo)

    def step(self, u: torch.Tensor, active: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One period of the rows `active` (B,) under the controls `u` (B, m): reward, terminated and
        truncated (B,) (0 / False in the other rows, whose state stays)."""
        S, B = self.periods, self.B
        dW = self.noise[self.k.clamp(max=S - 1), torch.arange(B)]  # (B, substeps, w): each row's own period
        with torch.no_grad():
            x_next = self.experiment.integrator.step(self.system, self.x, u, self.experiment.dt, dW)
        finite = torch.isfinite(x_next).all(dim=1)
        diverged = active & ~finite
        self.x = torch.where((active & finite)[:, None], x_next, self.x)
        self.k = torch.where(active, self.k + 1, self.k)
        self.diverged = self.diverged | diverged
        h = self.h()
        violated = active & (h <= 0).any(dim=1)
        at_goal = self.goal.reached(self.x)
        self.reached = self.reached | (active & at_goal)
        d = self.goal.distance(self.x)
        terminated = (
            diverged | (violated & self.terminate_on_violation) | (active & at_goal & self.terminate_on_goal)
        )
        failed = violated | diverged
        rest = (S - self.k).to(torch.float64) * d
        penalty = torch.where(failed, self.collision_penalty + torch.where(terminated, rest, 0.0), 0.0)
        reward = torch.where(active, -d - penalty, 0.0)
        truncated = active & (self.k >= S) & ~terminated
        return reward, terminated, truncated

    def h(self) -> torch.Tensor:
        """The barrier values h_j(x) (B, K)."""
        if not self.barriers:
            return self.x.new_zeros(self.B, 0)
        with torch.no_grad():
            return torch.stack([h(self.x) for h in self.barriers], dim=1).to(torch.float64)

    def info(self) -> dict[str, np.ndarray]:
        """The info fields of the current states, each with a leading axis B: `violated`, `diverged`,
        `goal_reached`, `at_goal`, `distance`, `h` (B, K), `t`, `episode`."""
        h = self.h()
        return {
            "violated": (h <= 0).any(dim=1).numpy(),
            "diverged": self.diverged.numpy().copy(),
            "goal_reached": self.reached.numpy().copy(),
            "at_goal": self.goal.reached(self.x).numpy(),
            "distance": self.goal.distance(self.x).numpy(),
            "h": h.numpy(),
            "t": (self.k.to(torch.float64) * self.experiment.dt).numpy(),
            "episode": self.ids.numpy().copy(),
        }


class SafetyEnv(gym.Env):
    """One copy of a configured closed loop as a `gymnasium.Env` (see the module docstring for the
    observation, action, reward, termination and info).

    Args:
        config: a YAML config path, a config dict (with its `model` section) or an `Experiment`.
        spread: perturb x0 by ±`x0_spread` of the config in each episode (training episodes); False starts
            every episode at x0 exactly (as held-out evaluation does).
        T: the horizon (s), default the config's.
        terminate_on_violation: end the episode when some barrier h_j(x) ≤ 0 (a collision).
        terminate_on_goal: end the episode when the goal region is reached.
        collision_penalty: c ≥ 0, subtracted from the reward of a failed period.
        dtype: the dtype of observations and actions (float64 keeps the state exact; np.float32 for libraries
            that want it).
    """

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's class attribute)

    def __init__(
        self,
        config: Config,
        *,
        spread: bool = True,
        T: float | None = None,
        terminate_on_violation: bool = True,
        terminate_on_goal: bool = False,
        collision_penalty: float = 10.0,
        dtype: Any = np.float64,
    ):
        self.experiment = _experiment(config, T)
        self._episodes = _Episodes(
            self.experiment,
            1,
            spread=spread,
            terminate_on_violation=terminate_on_violation,
            terminate_on_goal=terminate_on_goal,
            collision_penalty=collision_penalty,
        )
        self.dtype = np.dtype(dtype)
        self.observation_space, self.action_space = _spaces(self._episodes, self.dtype)
        self.render_mode = None
        self._done = True

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: the id `options["episode"]`, else the next one drawn from `np_random`."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"episode"})
        if unknown:
            raise ValueError(f"reset options has unknown key {unknown[0]!r}; the keys are ['episode']")
        episode = options.get("episode")
        if episode is None:
            episode = int(self.np_random.integers(0, _ID_RANGE))
        self._episodes.reset([0], [_episode_id(episode)])
        self._done = False
        return self._observation(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """One control period under `action` (m,) held constant."""
        if self._done:
            raise gym.error.ResetNeeded("call reset() before step(): the episode has ended or not started")
        u = self._episodes.clip(action)
        reward, terminated, truncated = self._episodes.step(u, torch.ones(1, dtype=torch.bool))
        self._done = bool(terminated[0] or truncated[0])
        return self._observation(), float(reward[0]), bool(terminated[0]), bool(truncated[0]), self._info()

    @property
    def state(self) -> torch.Tensor:
        """The current state x (n,), float64 (a copy)."""
        return self._episodes.x[0].clone()

    @property
    def episode_id(self) -> int:
        """The id of the current episode (`Experiment.episodes`)."""
        return int(self._episodes.ids[0])

    def _observation(self) -> np.ndarray:
        return self._episodes.x[0].numpy().astype(self.dtype, copy=True)

    def _info(self) -> dict[str, Any]:
        """`violated`, `diverged`, `goal_reached`, `at_goal`, `distance`, `h` (K,), `t`, `episode`."""
        return {k: _scalar(v[0]) for k, v in self._episodes.info().items()}


class SafetyVectorEnv(VectorEnv):
    """B copies of a configured closed loop stepped as one batch, a `gymnasium.vector.VectorEnv`: one
    integrator call on (B, n) per step. Copy i behaves exactly as a `SafetyEnv` seeded with seed + i
    (`gymnasium.vector.SyncVectorEnv` of B `SafetyEnv`s gives the same observations, rewards, flags and
    infos); it is auto-reset in the step after its episode ends (`AutoresetMode.NEXT_STEP`: that step's
    action is ignored, its reward is 0).

    Args:
        config: as `SafetyEnv`.
        num_envs: B ≥ 1.
        spread, T, terminate_on_violation, terminate_on_goal, collision_penalty, dtype: as `SafetyEnv`.

    Memory: the Brownian paths of the running episodes, B · S · substeps · w · 8 bytes (the car at B = 1000:
    12.8 MB; the 60 s pendulum: 384 kB per copy).
    """

    metadata: dict[str, Any] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}  # noqa: RUF012

    def __init__(
        self,
        config: Config,
        num_envs: int,
        *,
        spread: bool = True,
        T: float | None = None,
        terminate_on_violation: bool = True,
        terminate_on_goal: bool = False,
        collision_penalty: float = 10.0,
        dtype: Any = np.float64,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        self.experiment = _experiment(config, T)
        self._episodes = _Episodes(
            self.experiment,
            num_envs,
            spread=spread,
            terminate_on_violation=terminate_on_violation,
            terminate_on_goal=terminate_on_goal,
            collision_penalty=collision_penalty,
        )
        self.num_envs = num_envs
        self.dtype = np.dtype(dtype)
        self.single_observation_space, self.single_action_space = _spaces(self._episodes, self.dtype)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = None
        self._rngs: list[np.random.Generator] | None = None
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._started = False

    def reset(
        self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode in every copy, or in those of `options["reset_mask"]` (B,) bool.

        `seed`: an int s seeds copy i with s + i, a list seeds each copy, None keeps the copies' generators
        (random ones on the first reset). `options["episodes"]`: the episode ids of the copies reset (one
        per copy in the mask), instead of the next ids drawn from each copy's generator.
        """
        B = self.num_envs
        options = dict(options or {})
        unknown = sorted(set(options) - {"reset_mask", "episodes"})
        if unknown:
            raise ValueError(
                f"reset options has unknown key {unknown[0]!r}; the keys are ['episodes', 'reset_mask']"
            )
        mask = options.get("reset_mask")
        if mask is None:
            mask = np.ones(B, dtype=bool)
        mask = np.asarray(mask)
        if mask.shape != (B,) or mask.dtype != np.bool_ or not mask.any():
            raise ValueError(
                f"options['reset_mask'] must be a ({B},) bool array with some True, got {mask!r}"
            )
        seeds: list[int | None]
        if seed is None:
            seeds = [None] * B
        elif isinstance(seed, int | np.integer):
            seeds = [int(seed) + i for i in range(B)]
        else:
            seeds = list(seed)
            if len(seeds) != B:
                raise ValueError(f"seed as a list must have num_envs = {B} entries, got {len(seeds)}")
        if self._rngs is None:
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
        else:
            self._rngs = [
                seeding.np_random(s)[0] if s is not None and mask[i] else g
                for i, (s, g) in enumerate(zip(seeds, self._rngs, strict=True))
            ]
        if isinstance(seed, int | np.integer):
            self._np_random, self._np_random_seed = seeding.np_random(int(seed))
        rows = np.flatnonzero(mask).tolist()
        episodes = options.get("episodes")
        if episodes is None:
            ids = [int(self._rngs[i].integers(0, _ID_RANGE)) for i in rows]
        else:
            ids = [_episode_id(e) for e in np.asarray(episodes).reshape(-1).tolist()]
            if len(ids) != len(rows):
                raise ValueError(f"options['episodes'] must give {len(rows)} ids (one per copy reset)")
        self._episodes.reset(rows, ids)
        self._autoreset[mask] = False
        self._started = True
        return self._observation(), _vector_info(self._episodes.info(), mask)

    def step(self, actions: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """One control period of every running copy under `actions` (B, m); copies whose episode ended in
        the previous step start their next episode instead."""
        if not self._started:
            raise gym.error.ResetNeeded("call reset() before step()")
        ep = self._episodes
        u = ep.clip(actions)
        restart = self._autoreset.copy()
        reward, terminated, truncated = ep.step(u, torch.from_numpy(~restart))
        rows = np.flatnonzero(restart).tolist()
        assert self._rngs is not None
        ep.reset(rows, [int(self._rngs[i].integers(0, _ID_RANGE)) for i in rows])
        terminated, truncated = terminated.numpy().copy(), truncated.numpy().copy()
        self._autoreset = terminated | truncated
        info = _vector_info(ep.info(), np.ones(self.num_envs, dtype=bool))
        return self._observation(), reward.numpy().copy(), terminated, truncated, info

    @property
    def state(self) -> torch.Tensor:
        """The current states x (B, n), float64 (a copy)."""
        return self._episodes.x.clone()

    @property
    def episode_ids(self) -> np.ndarray:
        """The ids of the current episodes (B,) (`Experiment.episodes`)."""
        return self._episodes.ids.numpy().copy()

    def _observation(self) -> np.ndarray:
        return self._episodes.x.numpy().astype(self.dtype, copy=True)


def _spaces(episodes: _Episodes, dtype: np.dtype) -> tuple[spaces.Box, spaces.Box]:
    """Observation Box(−∞, ∞, (n,)) and action Box(u_lo, u_hi) of the config's layer."""
    n = episodes.system.state_dim
    observation = spaces.Box(-np.inf, np.inf, shape=(n,), dtype=dtype)
    action = spaces.Box(episodes.u_lo.numpy().astype(dtype), episodes.u_hi.numpy().astype(dtype), dtype=dtype)
    return observation, action


def _episode_id(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"an episode id must be an int >= 0, got {value!r}")
    return int(value)


def _scalar(value: np.ndarray) -> Any:
    """One copy's info entry: a Python bool / int / float for a 0-d entry, an array otherwise."""
    if value.ndim:
        return value.copy()
    return value.item()


def _vector_info(fields: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, Any]:
    """Vector-env info: each field (B, …) with its mask `_key` (B,) (gymnasium's convention)."""
    info: dict[str, Any] = {}
    for key, value in fields.items():
        if value.ndim == 1 and value.dtype != np.bool_:
            value = value.astype(np.int64 if np.issubdtype(value.dtype, np.integer) else np.float64)
        info[key] = np.where(mask.reshape(-1, *([1] * (value.ndim - 1))), value, np.zeros_like(value))
        info[f"_{key}"] = mask.copy()
    return info


# -- the filter -------------------------------------------------------------------------------------------


class _LayerFilter:
    """u = layer.solve(state_fn(obs), u_ref = action).u for a batch, and the solve's report."""

    def __init__(self, layer: SafetyLayer | str | os.PathLike, state_fn: StateFn | None):
        if isinstance(layer, str | os.PathLike):
            layer = load_safety_layer(layer)
        if not isinstance(layer, SafetyLayer):
            raise ValueError(f"layer must be a SafetyLayer or a layer file, got {type(layer).__name__}")
        self.layer = layer
        self.state_fn = state_fn
        self.m = layer.system.control_dim
        self.n = layer.system.state_dim
        lo, hi = layer.u_lo.detach().cpu(), layer.u_hi.detach().cpu()
        finite = torch.isfinite(lo) & torch.isfinite(hi)
        self.scale = float(torch.where(finite, hi - lo, 1.0).max())

    def check_space(self, space: gym.Space, shape: tuple[int, ...]) -> None:
        """The environment's action space must be a Box of `shape`; warn where it cuts the layer's box."""
        if not isinstance(space, spaces.Box) or space.shape != shape:
            raise ValueError(
                f"the environment's action space must be a Box of shape {shape} (the layer's control_dim "
                f"{self.m}), got {space}"
            )
        low = np.broadcast_to(space.low, shape).reshape(-1, self.m)
        high = np.broadcast_to(space.high, shape).reshape(-1, self.m)
        lo, hi = self.layer.u_lo.detach().cpu().numpy(), self.layer.u_hi.detach().cpu().numpy()
        if (low > lo).any() or (high < hi).any():
            warnings.warn(
                f"the environment's action space [{low.min(0).tolist()}, {high.max(0).tolist()}] is smaller "
                f"than the layer's box [{lo.tolist()}, {hi.tolist()}]: a filtered action clipped into it may "
                "void the layer's certificate",
                stacklevel=3,
            )

    def states(self, obs: Any, batch: int) -> torch.Tensor:
        x = obs if self.state_fn is None else self.state_fn(obs)
        if isinstance(x, torch.Tensor):
            x = x.detach().to(device="cpu", dtype=torch.float64)
        else:
            x = torch.from_numpy(np.array(x, dtype=np.float64))
        if x.numel() != batch * self.n:
            raise ValueError(
                f"state_fn(obs) must give {batch} state(s) of dimension {self.n}, got shape {tuple(x.shape)}"
            )
        device = self.layer.u_lo.device
        return x.reshape(batch, self.n).to(device)

    def __call__(self, obs: Any, action: Any, batch: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Controls u (B, m) float64 and the report fields (each with a leading axis B)."""
        x = self.states(obs, batch)
        a = np.asarray(action, dtype=np.float64)
        if a.size != batch * self.m:
            raise ValueError(f"action must have {batch * self.m} entries ({batch} × {self.m}), got {a.shape}")
        u_ref = torch.from_numpy(a.reshape(batch, self.m).copy()).to(x.device)
        with torch.enable_grad():  # the reference tower engine differentiates the towers (as `simulate`)
            res = self.layer.solve(x, u_ref)
        with torch.no_grad():
            u = res.u.detach().to(torch.float64)
            h = (
                torch.stack([t.function(x) for t in self.layer.barriers], dim=1).to(torch.float64)
                if len(self.layer.barriers)
                else x.new_zeros(batch, 0)
            )
            modified = torch.linalg.vector_norm(u - u_ref, dim=1) > _MODIFIED_RTOL * self.scale

        def np_(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().numpy().copy()

        report = {
            "certified": np_(res.certified),
            "feasible": np_(res.feasible),
            "recovery": np_(res.recovery),
            "lyapunov_in_domain": np_(res.lyapunov_in_domain),
            "delta": np_(res.delta.to(torch.float64)),
            "barrier_margin": np_(res.barrier_margin.to(torch.float64)),
            "h": np_(h),
            "barrier_violation": np_(res.barrier_violation.to(torch.float64)),
            "u_ref": np_(u_ref),
            "u": np_(u),
            "modified": np_(modified),
        }
        return np_(u), report


def _to_space(u: np.ndarray, space: spaces.Box) -> np.ndarray:
    """u in the space's dtype, clipped into it (rounding to float32 never leaves a float32 box)."""
    return np.clip(u.astype(space.dtype), space.low, space.high).astype(space.dtype)


class SafetyFilter(gym.Wrapper):
    """A gymnasium environment whose actions pass through a safety layer:

        x = state_fn(obs),   u = layer.solve(x[None], u_ref = action[None]).u[0]   (one state (1, n))

    the environment receives u (in its action space's dtype, clipped into that space), and
    `info["safety"]` reports the solve (module docstring). The agent still acts in the environment's action
    space.

    Args:
        env: any `gymnasium.Env` with a Box action space of shape (m,), m the layer's control dimension.
        layer: a `SafetyLayer`, or the path of a layer file (`load_safety_layer`).
        state_fn: obs → the layer's state x (n,) (array-like or tensor); default the identity.
    """

    def __init__(self, env: gym.Env, layer: SafetyLayer | str | os.PathLike, state_fn: StateFn | None = None):
        if isinstance(env, VectorEnv):
            raise ValueError("env is a VectorEnv: filter it with VectorSafetyFilter (or filter_actions)")
        super().__init__(env)
        self._filter = _LayerFilter(layer, state_fn)
        self._filter.check_space(env.action_space, (self._filter.m,))
        self._obs: Any = None

    @property
    def layer(self) -> SafetyLayer:
        return self._filter.layer

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        u, report = self._filter(self._obs, action, 1)
        obs, reward, terminated, truncated, info = self.env.step(_to_space(u[0], self.env.action_space))
        self._obs = obs
        return (
            obs,
            reward,
            terminated,
            truncated,
            {**info, "safety": {k: _scalar(v[0]) for k, v in report.items()}},
        )


class VectorSafetyFilter(VectorWrapper):
    """`SafetyFilter` for a vector environment: one batched solve per step,

        x = state_fn(obs) (B, n),   u = layer.solve(x, u_ref = actions).u (B, m),

    and `info["safety"]` with each field's leading axis B and its mask (`_key`, and `info["_safety"]`), as
    `SyncVectorEnv` of B `SafetyFilter`s would give: in the auto-reset step of a copy (`NEXT_STEP` mode,
    its action ignored) its mask is False and its entries 0, and without any copy solved there is no
    `info["safety"]`.

    Args:
        env: a `gymnasium.vector.VectorEnv` with a Box action space of shape (B, m).
        layer: a `SafetyLayer`, or the path of a layer file.
        state_fn: the batch of observations → states (B, n); default the identity.
    """

    def __init__(
        self, env: VectorEnv, layer: SafetyLayer | str | os.PathLike, state_fn: StateFn | None = None
    ):
        if not isinstance(env, VectorEnv):
            raise ValueError("env is not a VectorEnv: filter it with SafetyFilter (or filter_actions)")
        super().__init__(env)
        self._filter = _LayerFilter(layer, state_fn)
        self._filter.check_space(env.action_space, (env.num_envs, self._filter.m))
        self._obs: Any = None
        self._ignored = np.zeros(env.num_envs, dtype=bool)  # copies auto-reset in the next step

    @property
    def layer(self) -> SafetyLayer:
        return self._filter.layer

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        mask = (options or {}).get("reset_mask")  # read first: SyncVectorEnv pops it from `options`
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        self._ignored = np.zeros(self.env.num_envs, dtype=bool) if mask is None else self._ignored & ~mask
        return obs, info

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        B = self.env.num_envs
        u, report = self._filter(self._obs, actions, B)
        obs, reward, terminated, truncated, info = self.env.step(_to_space(u, self.env.action_space))
        self._obs = obs
        solved = ~self._ignored
        if self.env.metadata.get("autoreset_mode", AutoresetMode.NEXT_STEP) == AutoresetMode.NEXT_STEP:
            self._ignored = np.asarray(terminated) | np.asarray(truncated)
        if solved.any():
            info = {**info, "safety": _vector_info(report, solved), "_safety": solved}
        return obs, reward, terminated, truncated, info


def filter_actions(
    env: gym.Env | VectorEnv, layer: SafetyLayer | str | os.PathLike, state_fn: StateFn | None = None
) -> SafetyFilter | VectorSafetyFilter:
    """`SafetyFilter(env, …)` for an environment, `VectorSafetyFilter(env, …)` for a vector environment."""
    if isinstance(env, VectorEnv):
        return VectorSafetyFilter(env, layer, state_fn)
    return SafetyFilter(env, layer, state_fn)
