# Mode (b) on the paper's three-obstacle car: a policy network π_θ(x) (tanh MLP 64-64, scaled into the
# box) gives u_ref and is trained jointly with every gain of the layer, from the same deliberately poor
# d = 0 as configs/car_three_obstacles_paper.yaml (the paper's CLF, u_ref = 0). The layer filters the
# policy: a hard row is never relaxed for it. The pendulum's recipe on the compiled period (training steps
# only, `compile: training`): 80 Adam steps of 64 episodes, both rates on a cosine schedule to 10 %, the
# goal term as a mean over the last 1 s (`goal_window`) at 10 times its default weight, validation on 256
# held-out episodes every 10 steps. At the goal's default weight the time integral of the distance (arrive
# early) outweighed staying: the policy drove through the goal or circled it (963/1000 at the goal at 8 s
# with the eager 40-step recipe before this one, 878/1000 with this recipe at weight 1; docs/devnotes/
# closed_loop.md §24). `python train.py fit --config configs/car_three_obstacles_policy.yaml`: 5 minutes on
# 2 cores with inductor's cache empty (the first step, compiling, about 1 minute); it exports step 30:
# 1000/1000 held-out goals, 1000/1000 at the goal at T, no infeasible or recovery period.
seed_everything: 0
trainer:
  max_steps: 80
  val_check_interval: 10
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  default_root_dir: runs/car_three_obstacles_policy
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
  lr: 0.05
  policy: {hidden: [64, 64]}
  policy_lr: 0.003
  lr_schedule: cosine
  lr_final: 0.1
  loss: {goal: 10.0}  # 10× its default: stay at the goal, not only arrive early (goal_integral)
  goal_window: 1.0  # the goal term as a mean over the last 1 s of the horizon
  state_grad_clip: 3.2  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  checkpoint_every: null  # the whole 8 s graph (the fit peaks at 1.1 GB resident)
  compile: training  # the training steps' periods compiled (hdsc_torch.sim); validation and the held-out tables eager
data:
  batch_size: 64
  train_episodes: 1280
  val_episodes: 256
  test_episodes: 1000
