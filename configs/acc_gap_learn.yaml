# Learning the ACC gap layer's gains and d (mode a, u_ref = 0) at σ = 0.5, from the hand-set gains of
# configs/acc_gap.yaml (its header: the source and the constants), on the full 20 s horizon (the gap
# closes only after about 12 s), 8 steps of batch 8 (about 15 s a step on 2 shared cores).
#   python train.py fit --config configs/acc_gap_learn.yaml
# configs/compare/acc_gap.yaml measures the learned layer over the full 20 s at every σ of the suite.
seed_everything: 0
trainer:
  max_steps: 8
  val_check_interval: 4
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  default_root_dir: runs/acc_gap_learn
model:
  layer:
    system:
      class: AdaptiveCruiseControl
      kwargs: {m: 1650.0, f0: 0.1, f1: 5.0, f2: 0.25, v_lead: 13.89, sigma: 0.5}
    barriers:
      - function: {class: AffineFunction, kwargs: {weights: [0.0, 1.0], offset: -10.0}}
        relative_degree: 2
        gamma: [100.0, 100.0]
        alpha: [1.0, 1.0]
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
  state_grad_clip: 0.8  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  causal_safety: true
  checkpoint_every: null
data:
  batch_size: 8
  train_episodes: 64
  val_episodes: 16
  test_episodes: 1000  # the held-out figures the fit prints (the suites measure 1,000 too)
  eval_batch_size: 1000
