# Adaptive cruise control with noise on the follower's speed: the headway barrier, r_b = 1, noise entering h.
# Model and constants: A. D. Ames, J. W. Grizzle, P. Tabuada, "Control barrier function based quadratic
# programs with application to adaptive cruise control", CDC 2014, and A. D. Ames, X. Xu, J. W. Grizzle,
# P. Tabuada, "Control barrier function based quadratic programs for safety critical systems", IEEE TAC 62(8),
# 2017 (arXiv:1609.06408), §V: m = 1650 kg, f0 = 0.1 N, f1 = 5 N s/m, f2 = 0.25 N s²/m², v_lead = 13.89 m/s,
# v_d = 24 m/s, T_h = 1.8 s, |F_w| ≤ 0.3 m g (g = 9.81 m/s²: 4855.95 N). SI units throughout, as in the
# source. Ours, not the source's: Brownian noise σ dW on v (σ in m/s per √s; hdsc_torch.systems.acc), the
# start v0 = 20 m/s, z0 = 100 m, the horizon, the gains, and u_ref = 0 (the paper's problem, mode a).
# Barrier: headway h = z − T_h v > 0, relative degree 1, ∇hᵀΣ = −T_h σ ≠ 0. CLF: V = (v − v_d)², r_l = 1.
# The CLF asks for v_d = 24 m/s; the lead drives at 13.89 m/s, so every safe controller ends up following
# it. Task (ours): settled into following, |v − v_lead| ≤ 0.5 m/s.
seed_everything: 0
trainer:
  max_steps: 20
  val_check_interval: 10
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  default_root_dir: runs/acc_headway
model:
  layer:
    system:
      class: AdaptiveCruiseControl
      kwargs: {m: 1650.0, f0: 0.1, f1: 5.0, f2: 0.25, v_lead: 13.89, sigma: 0.5}
    barriers:
      - function: {class: AffineFunction, kwargs: {weights: [-1.8, 1.0], offset: 0.0}}
        relative_degree: 1
        gamma: [100.0]
        alpha: [1.0]
    lyapunov:
      function: {class: QuadraticLyapunov, kwargs: {goal: [24.0], dims: [0], weight: 1.0}}
      relative_degree: 1
      upsilon: []
      beta: []
      d: 0.0
      decay: 1.0
    Q: [1.0]
    p: 1000.0
    u_lo: [-4855.95]
    u_hi: [4855.95]
  task: {target: [13.89], dims: [0], tolerance: 0.5}
  x0: [20.0, 100.0]
  x0_spread: [1.0, 5.0]
  T: 20.0
  dt: 0.02
  integrator: {method: rk4, substeps: 1}
  lr: 0.1
  state_grad_clip: 3.2  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  causal_safety: true
  checkpoint_every: null
data:
  batch_size: 32
  train_episodes: 320
  val_episodes: 64
  test_episodes: 1000
