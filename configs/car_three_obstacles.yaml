# The paper's 2-D car with three obstacles (paper §VI), learned: `python train.py fit` (the default).
# One barrier tower and one hard QP row per obstacle; the safe set is their intersection (docs/theory.md
# §9.2); r_b = 2; u_ref = 0 (the paper's problem, mode a). Start (0, 0) heading 0 (+y) at v0 = 1 m/s.
# Q: the paper's diagonal [1000, 10], read as (u_v, u_θ) — docs/devnotes/closed_loop.md §2.
# The Lyapunov function is not the paper's ½‖p − g‖² (r_l = 2), whose row loses its control authority at
# the goal, so that its cars drive through it (286/1000 still at the goal at T after training), but the
# backstepping CLF ½‖e‖² + ½‖ṗ − v_d(e)‖² with r_l = 1 (hdsc_torch.functions.BacksteppingLyapunov,
# docs/theory.md §4): v_d = −λe bounded at 2 m/s (faster, the gap between (1, 4) and (3, 2.5) makes the
# hard rows infeasible within the box), the decay c = 2 and d = 0.02 (a car at rest within √(2d/c) = 0.14 m
# of the goal satisfies the row; d must exceed the Itô floor ½σ² = 0.005 at rest), p = 1e5 so that the
# relaxed row is paid for. The paper's form is configs/car_three_obstacles_paper.yaml. Training learns
# every gain and d.
seed_everything: 0
trainer:
  max_steps: 30  # on the compiled period (model.compile below) 30 steps take less time than 20 eager ones did (docs/devnotes/closed_loop.md §16)
  val_check_interval: 10
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  default_root_dir: runs/car_three_obstacles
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
      function:
        class: BacksteppingLyapunov
        kwargs: {goal: [4.0, 4.0], dims: [0, 1], gain: 1.0, weight: 1.0, max_speed: 2.0}
      relative_degree: 1
      d: 0.02
      decay: 2.0
    Q: [10.0, 1000.0]
    p: 100000.0
    u_lo: [-10.0, -3.0]
    u_hi: [10.0, 3.0]
  task: {target: [4.0, 4.0], dims: [0, 1], tolerance: 0.3}
  x0: [0.0, 0.0, 0.0, 1.0]
  x0_spread: [0.05, 0.05, 0.05, 0.05]
  T: 8.0
  dt: 0.01
  lr: 0.03  # at 0.1 the fit's outcome hung on rounding: eager 1000/1000 goals, compiled 799/1000 (docs/devnotes/closed_loop.md §16)
  state_grad_clip: 3.2  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  causal_safety: true  # safety terms judge the visited states at fixed gains (docs/devnotes/closed_loop.md §7)
  checkpoint_every: null  # the whole 8 s graph: about 1 GB at batch 32, and 3× faster than checkpointing
  compile: training  # the training steps' periods compiled (hdsc_torch.sim); validation and the held-out tables eager
data:
  batch_size: 32
  train_episodes: 960
  val_episodes: 64
  test_episodes: 1000
  eval_batch_size: 1000  # the held-out tables in one batch: half the time of four batches of 250
# The exported layer is deployed with the noise margin z = 4 (hdsc_torch.margin, docs/theory.md §7): the
# learned gains are trained without it (trained with it, 840/1000 goals); at deployment it took the same
# learned layer's infeasible + recovery periods from 6 + 8 to 0 + 0 of 800,000 at the same goals (with the
# paper's CLF, configs/car_three_obstacles_paper.yaml)
# (docs/results.md, the noise margin on the car).
export:
  noise_margin: {z: 4.0}
