# The paper's two-link pendulum with elastic actuators (paper §VI), r_b = r_l = 4: swing (θ1, θ2) from
# (−π/2, 0) to (π/2, 0) at rest while h = π² − θ1² > 0. The constants are not published: J1 = 1.0,
# J2 = 0.5 (J1 > J2), Jm = 0.1, k = 100, xi = 1 (as in a public reproduction of Nguyen & Sreenath 2016),
# sigma = 0.05 (the paper's). d = 1000 and Q = I as in the paper; the torque bounds are ours.
# With d = 1000 the Lyapunov row is inactive at rest (c = 1000, |e| ≈ 3e-15 with unit weights): with
# u_ref = 0 the QP returns u ≈ 0 and the pendulum stays at rest, safe and short of its goal
# (docs/devnotes/closed_loop.md §5: from rest no d or decay makes the tower ask for progress). 60 s are 6,000
# control periods, each integrated in 4 RK4 sub-steps (ElasticTwoLink.max_step(): explicit Euler at
# 0.01 s diverges on the spring-motor modes). A training step rolls out 6,000 periods with gradients,
# checkpointed in windows of 500 (memory of one window): minutes per step on 2 CPU cores.
# Goal: ‖(θ1, θ2) − (π/2, 0)‖ ≤ 0.1 rad and ‖(θ̇1, θ̇2)‖ ≤ 0.2 rad/s.
seed_everything: 0
trainer:
  max_steps: 5
  val_check_interval: 5
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  default_root_dir: runs/elastic_pendulum
model:
  layer:
    system:
      class: ElasticTwoLink
      kwargs: {J1: 1.0, J2: 0.5, Jm: 0.1, k: 100.0, xi: 1.0, sigma: 0.05}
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
      d: 1000.0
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
  T: 60.0
  dt: 0.01
  state_grad_clip: 0.8  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  checkpoint_every: 500
data:
  batch_size: 8
  train_episodes: 40
  val_episodes: 16
  test_episodes: 1000
