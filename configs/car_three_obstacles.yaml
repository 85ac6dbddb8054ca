# The paper's 2-D car with three obstacles (paper §VI): one barrier tower and one hard QP row per
# obstacle; the safe set is the intersection (docs/theory.md §9.2). r_b = r_l = 2. Start v0 = 1.0 m/s.
layer:
  system:
    class: Unicycle
    kwargs: {sigma: 0.1}
  barriers:
    - function: {class: Ball, kwargs: {center: [1.0, 1.0], radius: 0.4, dims: [0, 1], safe: outside}}
      relative_degree: 2
      gamma: [10.0, 10.0]
      alpha: [4.0, 4.0]
    - function: {class: Ball, kwargs: {center: [1.0, 4.0], radius: 0.4, dims: [0, 1], safe: outside}}
      relative_degree: 2
      gamma: [10.0, 10.0]
      alpha: [4.0, 4.0]
    - function: {class: Ball, kwargs: {center: [3.0, 2.5], radius: 0.6, dims: [0, 1], safe: outside}}
      relative_degree: 2
      gamma: [10.0, 10.0]
      alpha: [4.0, 4.0]
  lyapunov:
    function: {class: QuadraticLyapunov, kwargs: {goal: [4.0, 4.0], dims: [0, 1], weight: 0.5}}
    relative_degree: 2
    upsilon: [1.0]
    beta: [1.0]
    d: -2.0  # asks V̇_0 ≤ −2 (docs/closed_loop.md: with d ≥ 0 no tried gains reach the goal)
  Q: [10.0, 1000.0]  # the paper's diagonal [1000, 10], read as (u_v, u_θ): docs/closed_loop.md
  p: 1000.0
  u_lo: [-10.0, -3.0]
  u_hi: [10.0, 3.0]
  backend: exact
  mode: elastic
task:
  target: [4.0, 4.0]
  dims: [0, 1]
  tolerance: 0.3
simulation:
  x0: [0.0, 0.0, 0.0, 1.0]
  T: 8.0
  dt: 0.01
  trajectories: 1000
  seed: 0
