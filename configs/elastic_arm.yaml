# Beyond the paper: the coupled two-link arm with series-elastic actuators of Nguyen & Sreenath
# (`hdsc_torch.systems.ElasticArm`: uniform rods m = 1.0, 0.5 kg, l = 1.0 m, gravity 9.81, Jm = 0.1,
# k = 100, xi = 1, sigma = 0.05 on the motor channels; the dynamics are written with
# torch.linalg.solve(D(θ), …), which the fast engine translates). The pendulum's task: swing (θ1, θ2) from
# (−π/2, 0) to (π/2, 0) while h = π² − θ1² > 0 (r_b = 4), here against gravity (θ1 from the downward
# vertical) and with the links coupled through D(θ) and C(θ, θ̇). 20 s (not the pendulum's 60 s: the arm
# takes 6 RK4 sub-steps per 0.01 s period, ElasticArm.max_step()), d = 1, Q = I, p = 1000, torques in
# [−50, 50] (gravity at the goal needs 12.3 N m at the first joint).
seed_everything: 0
trainer:
  max_steps: 5
  val_check_interval: 5
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  default_root_dir: runs/elastic_arm
model:
  layer:
    system:
      class: ElasticArm
      kwargs: {m1: 1.0, m2: 0.5, l1: 1.0, l2: 1.0, g: 9.81, Jm: 0.1, k: 100.0, xi: 1.0, sigma: 0.05}
    barriers:
      - function: {class: Ball, kwargs: {center: [0.0], radius: 3.141592653589793, dims: [0], safe: inside}}
        relative_degree: 4
        gamma: [1.0, 1.0, 1.0, 1.0]
        alpha: [1.0, 1.0, 1.0, 1.0]
    lyapunov:
      function: {class: QuadraticLyapunov, kwargs: {goal: [1.5707963267948966, 0.0], dims: [0, 1], weight: 0.5}}
      relative_degree: 4
      upsilon: [1.0, 1.0, 1.0]
      beta: [1.0, 1.0, 1.0]
      d: 1.0
    lyapunov_fallback: reference
    Q: [1.0, 1.0]
    p: 1000.0
    u_lo: [-50.0, -50.0]
    u_hi: [50.0, 50.0]
  task:
    target: [1.5707963267948966, 0.0]
    dims: [0, 1]
    tolerance: 0.1
    rate_dims: [4, 5]
    rate_tolerance: 0.2
  x0: [-1.5707963267948966, 0.0, -1.5707963267948966, 0.0, 0.0, 0.0, 0.0, 0.0]
  T: 20.0
  dt: 0.01
  state_grad_clip: 0.8  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  checkpoint_every: 500
data:
  batch_size: 8
  train_episodes: 40
  val_episodes: 16
  test_episodes: 1000
