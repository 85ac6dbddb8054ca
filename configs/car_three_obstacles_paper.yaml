# The paper's 2-D car with three obstacles (paper §VI) with the paper's Lyapunov function V_0 = ½‖p − g‖²,
# r_l = 2, learned: `python train.py fit --config configs/car_three_obstacles_paper.yaml`. The default
# (configs/car_three_obstacles.yaml) differs only in its CLF: this one's row has no control authority at the
# goal (docs/theory.md §4), so that its learned cars reach the goal and drive through it.
# One barrier tower and one hard QP row per obstacle; the safe set is their intersection (docs/theory.md
# §9.2); r_b = r_l = 2; u_ref = 0 (the paper's problem, mode a). Start (0, 0) heading 0 (+y) at v0 = 1 m/s.
# Q: the paper's diagonal [1000, 10], read as (u_v, u_θ) — docs/devnotes/closed_loop.md §2.
# The Lyapunov margin starts at the deliberately poor d = 0: with it no car reaches the goal (0/100 in the
# sweep of docs/devnotes/closed_loop.md §3; the before/after table printed at the end of fit measures it on 1,000
# held-out episodes). Training learns every gain and d.
seed_everything: 0
trainer:
  max_steps: 20  # 30 steps picked step 20 (best val/objective) on the slower machine of docs/devnotes/closed_loop.md §7
  val_check_interval: 10
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  default_root_dir: runs/car_three_obstacles_paper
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
  T: 8.0
  dt: 0.01
  lr: 0.1
  state_grad_clip: 3.2  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  causal_safety: true  # safety terms judge the visited states at fixed gains (docs/devnotes/closed_loop.md §7)
  checkpoint_every: null  # the whole 8 s graph: about 1 GB at batch 32, and 3× faster than checkpointing
data:
  batch_size: 32
  train_episodes: 960
  val_episodes: 64
  test_episodes: 1000
# The exported layer is deployed with the noise margin z = 4 (hdsc_torch.margin, docs/theory.md §7): the
# learned gains are trained without it (trained with it, 840/1000 goals); at deployment it took the same
# learned layer's infeasible + recovery periods from 6 + 8 to 0 + 0 of 800,000 at the same goals
# (docs/results.md, the noise margin on the car).
export:
  noise_margin: {z: 4.0}
