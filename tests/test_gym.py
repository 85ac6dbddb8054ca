"""The gymnasium bridge (`hdsc_torch.gym`, the optional extra `hdsc_torch[gym]`).

* gymnasium's own checker passes on the environments (the car, the pendulum) and on the filtered car;
* the vector environment is B single environments: it equals `SyncVectorEnv` of B `SafetyEnv`s, step by
  step (auto-resets, collisions and truncations included), and `hdsc_torch.sim.simulate` with the same
  controls and Brownian paths, to 1e−12; the vector filter equals B single filters;
* the filter converts float32 actions of another environment, through a map from observation to state;
* the bar: 1,000 held-out episodes of the three-obstacle car driven by a scripted goal-seeking policy
  collide without the filter and never through it.
"""

from __future__ import annotations

import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import SyncVectorEnv  # noqa: E402

from hdsc_torch import load_safety_layer  # noqa: E402
from hdsc_torch.experiment import TEST_EPISODES, Experiment, load_config  # noqa: E402
from hdsc_torch.gym import (  # noqa: E402
    SafetyEnv,
    SafetyFilter,
    SafetyVectorEnv,
    VectorSafetyFilter,
    filter_actions,
    make_env,
)
from hdsc_torch.sim import simulate  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CAR = ROOT / "configs" / "car_three_obstacles.yaml"
PENDULUM = ROOT / "configs" / "elastic_pendulum.yaml"
#: what gymnasium's checker says about any environment of this kind (an asymmetric control box, an
#: unbounded state, no registry spec, a wrapper): advice, not failures. Anything else fails the test.
_ADVICE = ("symmetric and normalized", "is probably too", "render modes", "different from the unwrapped")


@pytest.fixture(scope="module")
def car() -> Experiment:
    return Experiment.from_config(load_config(CAR))


@pytest.fixture(scope="module")
def car_layer_file(car: Experiment, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The car config's layer, written to a file and read back by the filter (`load_safety_layer`)."""
    path = tmp_path_factory.mktemp("layer") / "safety_layer.pt"
    car.layer.save(path)
    return path


def goal_seeking(obs: np.ndarray, goal=(4.0, 4.0), v_max=1.5, k_heading=4.0, k_speed=2.0) -> np.ndarray:
    """A scripted proportional controller for the unicycle [x, y, θ, v] (θ from +y), float32 (B, 2):
    u_θ = k_θ wrap(atan2(g_x − x, g_y − y) − θ), u_v = k_v (v_max min(1, ‖g − p‖) − v), in the box. It drives
    straight at the goal, through the obstacle at (1, 1)."""
    obs = np.atleast_2d(obs)
    dx, dy = goal[0] - obs[:, 0], goal[1] - obs[:, 1]
    error = np.remainder(np.arctan2(dx, dy) - obs[:, 2] + np.pi, 2 * np.pi) - np.pi
    speed = v_max * np.minimum(1.0, np.hypot(dx, dy))
    u = np.stack([k_heading * error, k_speed * (speed - obs[:, 3])], axis=1)
    return np.clip(u, [-10.0, -3.0], [10.0, 3.0]).astype(np.float32)


def mixed(obs: np.ndarray) -> np.ndarray:
    """Even copies seek the goal (and collide), odd ones drive straight along +y (safe for a while)."""
    u = goal_seeking(obs)
    u[1::2] = 0.0
    return u


def _check(env) -> None:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    other = [str(w.message) for w in caught if not any(a in str(w.message) for a in _ADVICE)]
    assert not other, other


def assert_same(a, b, path: str = "", atol: float = 1e-12) -> None:
    """Nested infos / arrays equal: floats to `atol`, everything else exactly, and the same keys."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), (path, sorted(a), sorted(b))
        for key in a:
            assert_same(a[key], b[key], f"{path}.{key}", atol)
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape and a.dtype == b.dtype, (path, a.shape, b.shape, a.dtype, b.dtype)
    if np.issubdtype(a.dtype, np.floating):
        np.testing.assert_allclose(a, b, rtol=0, atol=atol, err_msg=path)
    else:
        np.testing.assert_array_equal(a, b, err_msg=path)


def test_import_without_gymnasium():
    """`import hdsc_torch` needs no gymnasium; `import hdsc_torch.gym` then says how to install it."""
    code = (
        "import sys; sys.modules['gymnasium'] = None\n"
        "import hdsc_torch, hdsc_torch.experiment, hdsc_torch.sim\n"
        "try:\n    import hdsc_torch.gym\nexcept ImportError as e:\n    print('IMPORT-ERROR', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert "IMPORT-ERROR" in out.stdout and "hdsc_torch[gym]" in out.stdout, out.stdout + out.stderr


def test_check_env_car_and_pendulum(car):
    _check(SafetyEnv(car))
    _check(SafetyEnv(car, dtype=np.float32, spread=False, terminate_on_goal=True))
    _check(make_env(PENDULUM))


def test_check_env_filtered(car, car_layer_file):
    env = SafetyFilter(SafetyEnv(car), car_layer_file)
    _check(env)
    obs, _ = env.reset(seed=3)
    info = env.step(goal_seeking(obs)[0])[4]
    safety = info["safety"]
    assert set(safety) == {
        "certified",
        "feasible",
        "recovery",
        "lyapunov_in_domain",
        "delta",
        "barrier_margin",
        "h",
        "barrier_violation",
        "u_ref",
        "u",
        "modified",
    }
    assert safety["certified"] and safety["feasible"] and not safety["recovery"]
    assert safety["h"].shape == safety["barrier_margin"].shape == (3,) and (safety["h"] > 0).all()
    assert safety["u_ref"].dtype == np.float64 and safety["u"].shape == (2,)


def test_reset_seeding_and_episodes(car):
    """reset(seed) reproduces an episode; options["episode"] picks one of `Experiment.episodes`."""
    env = SafetyEnv(car, spread=True)
    obs1, info1 = env.reset(seed=11)
    obs2, _ = env.reset(seed=11)
    np.testing.assert_array_equal(obs1, obs2)
    obs3, _ = env.reset()
    assert not np.array_equal(obs1, obs3)
    x0, _ = car.episodes(torch.tensor([info1["episode"]]), spread=True)
    np.testing.assert_array_equal(obs1, x0[0].numpy())
    obs, info = env.reset(options={"episode": 5})
    assert info["episode"] == 5
    np.testing.assert_array_equal(obs, car.episodes(torch.tensor([5]), spread=True)[0][0].numpy())
    with pytest.raises(gym.error.ResetNeeded):
        SafetyEnv(car).step(np.zeros(2))
    with pytest.raises(ValueError, match="unknown key"):
        env.reset(options={"x0": [0, 0, 0, 1]})


@pytest.mark.parametrize("system", ["car", "pendulum"])
def test_vector_env_equals_sync_vector_env(car, system):
    """B copies at once equal SyncVectorEnv of B SafetyEnvs (seeded s + i): observations, rewards, flags and
    infos to 1e−12, through collisions (terminated; the car), truncations at T and the auto-resets after
    them. The pendulum (4 RK4 sub-steps per period) with random torques over 0.1 s episodes."""
    if system == "car":
        B, T, steps, config = 4, 1.5, 330, car
    else:
        B, T, steps, config = 3, 0.1, 25, Experiment.from_config(load_config(PENDULUM))
    vec = SafetyVectorEnv(config, B, T=T)
    sync = SyncVectorEnv([lambda: SafetyEnv(config, T=T) for _ in range(B)])
    assert vec.metadata["autoreset_mode"] == sync.metadata["autoreset_mode"]
    rng = np.random.default_rng(0)
    obs_v, info_v = vec.reset(seed=7)
    obs_s, info_s = sync.reset(seed=7)
    assert_same(obs_v, obs_s)
    assert_same(info_v, info_s)
    ended = {"terminated": 0, "truncated": 0}
    for _ in range(steps):
        if system == "car":
            actions = mixed(obs_v) + rng.normal(0, 0.3, (B, 2)).astype(np.float32)
        else:
            actions = rng.uniform(-50, 50, (B, 2))
        out_v, out_s = vec.step(actions), sync.step(actions)
        for a, b in zip(out_v, out_s, strict=True):
            assert_same(a, b)
        obs_v = out_v[0]
        ended["terminated"] += int(out_v[2].sum())
        ended["truncated"] += int(out_v[3].sum())
    # the test saw the ways an episode ends, and the episodes after them
    assert ended["truncated"] >= B and (ended["terminated"] >= 1 or system == "pendulum"), ended


def test_vector_env_matches_simulate(car):
    """The vector env's states are `simulate`'s with the same controls and Brownian paths
    (`Experiment.episodes` of the env's episode ids), to 1e−12, up to and including a collision."""
    B, T = 6, 1.2
    env = SafetyVectorEnv(car, B, T=T)
    obs, info = env.reset(seed=1)
    ids = info["episode"]
    periods = round(T / car.dt)
    states, controls, done = [obs], [], np.zeros(B, dtype=bool)
    ended_at = np.full(B, periods)
    violated = np.zeros(B, dtype=bool)
    for k in range(periods):
        action = mixed(obs).astype(np.float64)
        stepped = ~done
        obs, reward, terminated, truncated, info = env.step(action)
        controls.append(np.where(done[:, None], 0.0, action))
        states.append(obs)
        newly = (terminated | truncated) & ~done
        ended_at[newly] = k + 1
        violated |= newly & info["violated"]
        done |= terminated | truncated
        distance = np.linalg.norm(obs[:, :2] - 4.0, axis=1)
        plain = stepped & ~terminated
        np.testing.assert_allclose(reward[plain], -distance[plain], rtol=0, atol=1e-12)
    assert done.all() and violated.any() and (~violated).any(), violated
    x0, noise = env.experiment.episodes(torch.as_tensor(ids), spread=True)
    u = torch.as_tensor(np.stack(controls))
    step = iter(range(periods))
    roll = simulate(
        car.layer.system,
        lambda x: u[next(step)],
        x0,
        T,
        car.dt,
        [t.function for t in car.layer.barriers],
        integrator=car.integrator,
        noise=noise,
        progress=False,
    )
    np.testing.assert_array_equal(roll.violated.numpy(), violated)
    x_env = np.stack(states)  # (S + 1, B, n)
    for b in range(B):
        k = ended_at[b] + 1
        np.testing.assert_allclose(x_env[:k, b], roll.x[:k, b].numpy(), rtol=0, atol=1e-12)


def test_vector_filter_equals_single_filters(car, car_layer_file):
    """One batched solve per step equals B single filtered envs (SyncVectorEnv), infos included."""
    B, T = 3, 0.3
    layer = load_safety_layer(car_layer_file)
    vec = VectorSafetyFilter(SafetyVectorEnv(car, B, T=T), layer)
    sync = SyncVectorEnv([lambda: SafetyFilter(SafetyEnv(car, T=T), layer) for _ in range(B)])
    assert isinstance(filter_actions(SafetyVectorEnv(car, 1), layer), VectorSafetyFilter)
    obs_v, info_v = vec.reset(seed=2)
    info_s = sync.reset(seed=2)[1]
    assert_same(info_v, info_s)
    for _ in range(35):
        actions = goal_seeking(obs_v)
        out_v, out_s = vec.step(actions), sync.step(actions)
        for a, b in zip(out_v, out_s, strict=True):
            assert_same(a, b)
        obs_v = out_v[0]
    assert out_v[4]["safety"]["u"].shape == (B, 2) and out_v[4]["_safety"].all()
    mask = np.array([True, False, True])  # a partial reset (SyncVectorEnv pops the mask: one copy each)
    reset_v = vec.reset(options={"reset_mask": mask.copy()})
    reset_s = sync.reset(options={"reset_mask": mask.copy()})
    for a, b in zip(reset_v, reset_s, strict=True):
        assert_same(a, b)
    actions = goal_seeking(reset_v[0])
    for a, b in zip(vec.step(actions), sync.step(actions), strict=True):
        assert_same(a, b)


class _Float32Car(gym.Env):
    """Another environment's car: observation (x, y, cos θ, sin θ, v) in float32, float32 actions, Euler
    steps in numpy — nothing of hdsc_torch. It records the actions it receives."""

    metadata = {"render_modes": []}  # noqa: RUF012

    def __init__(self):
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)
        self.action_space = gym.spaces.Box(np.array([-20, -5], np.float32), np.array([20, 5], np.float32))
        self.received: list[np.ndarray] = []

    def _obs(self):
        x, y, th, v = self.s
        return np.array([x, y, np.cos(th), np.sin(th), v], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = np.array([0.0, 0.0, 0.0, 1.0])
        return self._obs(), {}

    def step(self, action):
        self.received.append(action)
        th, v = self.s[2:]
        u_th, u_v = np.asarray(action, dtype=np.float64)
        self.s = self.s + 0.01 * np.array([v * np.sin(th), v * np.cos(th), v * u_th, u_v])
        return self._obs(), 0.0, False, False, {}


def test_filter_on_another_env(car_layer_file):
    """A foreign float32 environment: the state map obs → x, float32 in and out, within its action space."""
    layer = load_safety_layer(car_layer_file)
    inner = _Float32Car()

    def state_fn(o: np.ndarray) -> np.ndarray:
        return np.array([o[0], o[1], np.arctan2(o[3], o[2]), o[4]])

    env = SafetyFilter(inner, layer, state_fn=state_fn)
    obs, _ = env.reset(seed=0)
    for _ in range(60):
        action = np.array([0.0, 30.0], dtype=np.float32)  # outside both boxes: full throttle
        x = torch.tensor(state_fn(obs), dtype=torch.float64)[None]
        obs, _, _, _, info = env.step(action)
        sent = inner.received[-1]
        assert sent.dtype == np.float32 and inner.action_space.contains(sent)
        expected = layer.solve(x, torch.tensor(action, dtype=torch.float64)[None]).u[0].detach().numpy()
        np.testing.assert_allclose(info["safety"]["u"], expected, rtol=0, atol=1e-12)
        np.testing.assert_allclose(sent, expected.astype(np.float32), rtol=0, atol=0)
        assert info["safety"]["u"][1] <= 3.0 + 1e-12 and info["safety"]["modified"]
    with pytest.warns(UserWarning, match="void the layer's certificate"):
        small = _Float32Car()
        small.action_space = gym.spaces.Box(np.float32(-1), np.float32(1), (2,), np.float32)
        SafetyFilter(small, layer)
    with pytest.raises(ValueError, match="Box of shape"):
        bad = _Float32Car()
        bad.action_space = gym.spaces.Box(np.float32(-1), np.float32(1), (3,), np.float32)
        SafetyFilter(bad, layer)


def _run(env, ids: np.ndarray, policy) -> dict[str, np.ndarray]:
    """One episode per copy (the held-out ids `ids`), to its end: whether it collided, diverged, reached the
    goal, and when it ended; later (auto-reset) episodes are not counted."""
    B = env.num_envs
    obs, _ = env.reset(options={"episodes": ids})
    done = np.zeros(B, dtype=bool)
    out = {k: np.zeros(B, dtype=bool) for k in ("violated", "diverged", "goal_reached", "terminated")}
    out["steps"] = np.zeros(B, dtype=np.int64)
    out["recovery"] = out["infeasible"] = 0
    while not done.all():
        obs, _, terminated, truncated, info = env.step(policy(obs))
        running = ~done
        if "safety" in info:
            out["recovery"] += int((info["safety"]["recovery"] & running).sum())
            out["infeasible"] += int((~info["safety"]["feasible"] & running).sum())
        out["steps"] += running
        ended = (terminated | truncated) & running
        for key in ("violated", "diverged", "goal_reached"):
            out[key] |= ended & info[key]
        out["terminated"] |= terminated & running
        done |= ended
    return out


def test_thousand_episodes_goal_seeking_car(car, car_layer_file):
    """The bar: 1,000 held-out episodes (ids TEST_EPISODES + i, from x0, σ = 0.1 as configured, T = 8 s,
    800 periods) of a scripted goal-seeking policy on the three-obstacle car, batched through the vector
    env (one layer solve per period at batch 1,000). Alone the policy collides; through the filter with the
    config's layer (loaded from its file) no episode collides, and the goals reached are counted."""
    n = 1000
    ids = TEST_EPISODES + np.arange(n)
    env = SafetyVectorEnv(car, n, spread=False)
    start = time.perf_counter()
    bare = _run(env, ids, goal_seeking)
    bare_s = time.perf_counter() - start
    start = time.perf_counter()
    safe = _run(VectorSafetyFilter(env, car_layer_file), ids, goal_seeking)
    safe_s = time.perf_counter() - start
    print(
        f"\ngoal-seeking policy, {n} episodes: without the filter {bare['violated'].sum()} collisions, "
        f"{bare['goal_reached'].sum()} goals ({bare_s:.1f} s); through the filter {safe['violated'].sum()} "
        f"collisions, {safe['goal_reached'].sum()} goals, {safe['diverged'].sum()} diverged, "
        f"recovery {safe['recovery']} / infeasible {safe['infeasible']} of {safe['steps'].sum()} periods "
        f"({safe_s:.1f} s)"
    )
    assert bare["violated"].sum() >= n // 2  # the policy alone is unsafe: a meaningful test
    assert (bare["terminated"] == bare["violated"]).all()
    assert safe["violated"].sum() == 0 and safe["diverged"].sum() == 0
    assert (safe["steps"] == car.periods).all() and not safe["terminated"].any()  # every episode ran to T


def test_docs_gym_md_runs():
    """Every Python block of docs/gym.md runs, in order, from the repository root."""
    import os
    import re

    text = (ROOT / "docs" / "gym.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 2
    cwd = os.getcwd()
    os.chdir(ROOT)
    try:
        namespace: dict = {}
        for block in blocks:
            exec(compile(block, "docs/gym.md", "exec"), namespace)
    finally:
        os.chdir(cwd)
    assert namespace["info"]["safety"]["feasible"]
