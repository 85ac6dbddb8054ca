# A seconds-long end-to-end run of the whole pipeline (CI runs it): the three-obstacle car for 1 s (the
# first obstacle's row is active in that second, so the gains get gradients), a few training steps of 4
# episodes, validation, checkpoints, TensorBoard, the learned layer, the before/after table.
seed_everything: 0
trainer:
  max_steps: 3
  val_check_interval: 3
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  enable_progress_bar: false
  default_root_dir: runs/smoke
model:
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
    Q: [10.0, 1000.0]
    p: 1000.0
    u_lo: [-10.0, -3.0]
    u_hi: [10.0, 3.0]
  task: {target: [4.0, 4.0], dims: [0, 1], tolerance: 0.3}
  x0: [0.0, 0.0, 0.0, 1.0]
  x0_spread: [0.05, 0.05, 0.05, 0.05]
  T: 1.0
  dt: 0.01
  lr: 0.1
  state_grad_clip: 0.4  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  checkpoint_every: 25
data:
  batch_size: 4
  train_episodes: 12
  val_episodes: 8
  test_episodes: 16
  eval_batch_size: 8
