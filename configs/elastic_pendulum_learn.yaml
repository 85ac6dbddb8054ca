# Learning the pendulum's gains (mode a, u_ref = 0): the paper's two-link elastic pendulum of
# configs/elastic_pendulum.yaml, started from the hand-set gains of the comparison (γ = α = υ = β = 1,
# d = 1, `lyapunov_fallback: reference`; docs/devnotes/closed_loop.md §5), trained on a 20 s horizon (the swing
# takes about 5 s; the held-out metrics printed by fit are at 20 s, the comparison suite measures the
# learned layer at the paper's 60 s). `python train.py fit --config configs/elastic_pendulum_learn.yaml`:
# 60 Adam steps of 64 episodes on the compiled period, the goal and rate terms as means over the last 2 s
# (`goal_window`: settle at the goal, not pass through it at T), validation on 64 held-out episodes every 5
# steps; 17 minutes on one thread with its programs read back from inductor's cache, about 21 cold (the 12
# eager steps of 8 episodes before took 19). It exported step 55: 963/1000 held-out goals at 20 s and
# 764/1000 at the goal at T, from 94 and 0 with the hand-set gains (the 8-episode recipe: 25/1000; 30 steps
# of 64 episodes with the goal term at the final state only: 10/1000; docs/devnotes/closed_loop.md §22).
seed_everything: 0
trainer:
  max_steps: 60
  val_check_interval: 5
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_model_summary: false
  default_root_dir: runs/elastic_pendulum_learn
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
  T: 20.0
  loss: {rate: 1.0}
  goal_window: 2.0  # goal and rate as means over the last 2 s of the horizon
  dt: 0.01
  state_grad_clip: 0.8  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  checkpoint_every: 500
  compile: true  # each period one compiled program (hdsc_torch.sim), its validation and held-out tables too
data:
  batch_size: 64
  train_episodes: 640
  val_episodes: 64
  test_episodes: 1000
