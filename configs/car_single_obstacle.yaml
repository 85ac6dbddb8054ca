# The paper's 2-D car with one obstacle (paper §VI), r_b = r_l = 2, u_ref = 0 (mode a), learned like the
# three-obstacle default: `python train.py fit --config configs/car_single_obstacle.yaml` (50 steps, 4 min
# 22 s on 2 CPU cores: 0/1000 → 989/1000 held-out goals, 0 collisions, 0 infeasible and 0 recovery periods
# after; with 30 steps it stopped at 573/1000, docs/devnotes/closed_loop.md §7).
# Start (0, 0) heading 0 (along +y) at v0 = 1 m/s (v > 0: steering has no authority at v = 0); goal (4, 4).
# Q: the paper's diagonal [1000, 10], read as (u_v, u_θ) — docs/devnotes/closed_loop.md §2. The Lyapunov margin
# starts at d = 0, with which no car reaches the goal; hand-set, d = −2 reaches it in 1000/1000
# (`python -m hdsc_torch.evaluate --config configs/car_single_obstacle.yaml --set model.layer.lyapunov.d=-2.0`).
seed_everything: 0
trainer:
  max_steps: 50
  val_check_interval: 10
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  default_root_dir: runs/car_single_obstacle
model:
  layer:
    system:
      class: Unicycle
      kwargs: {sigma: 0.1}
    barriers:
      - function: {class: Ball, kwargs: {center: [3.0, 2.5], radius: 0.6, dims: [0, 1], safe: outside}}
        relative_degree: 2
        gamma: [10.0, 10.0]
        alpha: [1.0, 1.0]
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
  T: 8.0
  dt: 0.01
  lr: 0.1
  state_grad_clip: 3.2  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  checkpoint_every: null
data:
  batch_size: 32
  train_episodes: 960
  val_episodes: 64
  test_episodes: 1000
