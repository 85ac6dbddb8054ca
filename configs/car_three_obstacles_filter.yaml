# The paper's three-obstacle car as a safety filter: a goal-seeking nominal controller (GoToGoal: turn
# toward (4, 4), drive at up to 1.5 m/s) gives u_ref; the layer has the three barrier towers (r_b = 2) and
# no Lyapunov tower, so it changes the nominal control only where a barrier row requires it.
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
  Q: [10.0, 1000.0]  # as in the paper's car configs: steering cheap, acceleration dear
  u_lo: [-10.0, -3.0]
  u_hi: [10.0, 3.0]
controller:
  nominal: {class: GoToGoal, kwargs: {goal: [4.0, 4.0], v_max: 1.5}}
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
