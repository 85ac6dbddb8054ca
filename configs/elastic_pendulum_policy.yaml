# Mode (b) on the paper's two-link elastic pendulum (configs/elastic_pendulum.yaml): a policy network
# π_θ(x) (tanh MLP 64-64, scaled into the torque box) gives u_ref and is trained jointly with every gain of
# the layer, from the hand-set gains of the comparison (γ = α = υ = β = 1, d = 1, `lyapunov_fallback:
# reference`: off the Lyapunov domain the QP stays closest to the policy's torque). Trained on a 10 s horizon
# (the held-out metrics fit prints are at 10 s; the comparison suite measures the layer at the paper's 60 s):
# 60 Adam steps of 64 episodes on the compiled period, both rates on a cosine schedule to 10 %, the goal and
# rate terms as means over the last 2 s (`goal_window`: stay at the goal, not pass through it at T), the
# effort term at 0.2 (20 times its default), validation on 256 held-out episodes every 5 steps.
# With the default effort weight the policy learned to hold the links by chattering its motors (|u| ≈
# 21–32 of the box's 50 N·m, ∫‖u‖² = 8.5e4 over 60 s) and drifted off the goal after its 10 s; at 0.2 it
# holds them with |u| ≈ 0.5 N·m and stays (docs/devnotes/closed_loop.md §23).
# `python train.py fit --config configs/elastic_pendulum_policy.yaml`: 14 minutes on 2 cores with inductor's
# cache empty (compilation included; 10.5 minutes on one thread beside another fit with the period's
# programs read back from the cache, the same weights bit for bit); it exported step 55, its best
# validation: 1000/1000 held-out goals at 10 s, 1000/1000 at the goal at T, final distance 0.008.
seed_everything: 0
trainer:
  max_steps: 60
  val_check_interval: 5
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  default_root_dir: runs/elastic_pendulum_policy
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
  T: 10.0
  policy: {hidden: [64, 64]}
  policy_lr: 0.003
  lr_schedule: cosine
  lr_final: 0.1
  loss: {rate: 1.0, effort: 0.2}  # effort 20× its default: a policy that holds the goal without chattering
  goal_window: 2.0  # goal and rate as means over the last 2 s of the horizon
  dt: 0.01
  state_grad_clip: 0.8  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  checkpoint_every: 500
  compile: true  # each period one compiled program (hdsc_torch.sim), its validation and held-out tables too
data:
  batch_size: 64
  train_episodes: 640
  val_episodes: 256
  test_episodes: 1000
