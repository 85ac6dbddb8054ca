# The paper's 2-D car with three obstacles (DESIGN 2.7): one barrier tower and one hard QP row per
# obstacle; the safe set is the intersection (DESIGN 2.6.2). r_b = r_l = 2. Start v0 = 1.0 m/s.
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
    d: 0.0
  Q: [1000.0, 10.0]
  p: 1000.0
  u_lo: [-10.0, -3.0]
  u_hi: [10.0, 3.0]
  backend: exact
  mode: elastic
simulation:
  x0: [0.0, 0.0, 0.0, 1.0]
  T: 8.0
  dt: 0.01
  trajectories: 1000
  seed: 0
