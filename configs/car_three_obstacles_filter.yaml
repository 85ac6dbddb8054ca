# The paper's three-obstacle car as a safety filter: a goal-seeking nominal controller (GoToGoal: turn
# toward (4, 4), drive at up to 1.5 m/s; alone it collides in 1000/1000 paths) gives u_ref; the layer has
# the three barrier towers (r_b = 2) and no Lyapunov tower, so it changes the nominal control only where a
# barrier row requires it. Evaluate: `python -m hdsc_torch.evaluate --config configs/car_three_obstacles_filter.yaml`
# (0/1000 collisions, 1000/1000 goals: docs/devnotes/closed_loop.md §1). `fit` tunes the barrier gains around it
# (2.5 min: time to goal 4.51 → 4.12 s, but infeasible/recovery periods 22/69 → 46/136 of 800,000; §7).
seed_everything: 0
trainer:
  max_steps: 20
  val_check_interval: 10
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  default_root_dir: runs/car_three_obstacles_filter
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
    Q: [10.0, 1000.0]  # as in the paper's car configs: steering cheap, acceleration dear
    u_lo: [-10.0, -3.0]
    u_hi: [10.0, 3.0]
  nominal: {class: GoToGoal, kwargs: {goal: [4.0, 4.0], v_max: 1.5}}
  task: {target: [4.0, 4.0], dims: [0, 1], tolerance: 0.3}
  x0: [0.0, 0.0, 0.0, 1.0]
  T: 8.0
  dt: 0.01
  state_grad_clip: 3.2  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  checkpoint_every: null
data:
  batch_size: 32
  train_episodes: 640
  val_episodes: 64
  test_episodes: 1000
