# Mode (b) on the paper's three-obstacle car: a policy network π_θ(x) (tanh MLP 64-64, scaled into the
# box) gives u_ref and is trained jointly with every gain of the layer, from the same deliberately poor
# d = 0 as configs/car_three_obstacles.yaml (mode a, u_ref = 0). The layer filters the policy: a hard row
# is never relaxed for it. `python train.py fit --config configs/car_three_obstacles_policy.yaml`
# (about 6 minutes on 2 CPU cores). 40 steps at the gentler rates lr 0.05 and policy_lr 0.001: with 0.1 and
# 0.003 for 30 steps the joint training reached the goal in every training batch from step 6 to 17 and then
# collapsed into a detour (97/1000 held-out goals at step 30; docs/results.md).
seed_everything: 0
trainer:
  max_steps: 40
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
  policy_lr: 0.001
  state_grad_clip: 3.2  # ‖∂ℓ_b/∂x_k‖ ≤ c per trajectory, any batch size (hdsc_torch.sim.Backprop)
  checkpoint_every: null  # the whole 8 s graph: about 1 GB at batch 32, and 3× faster than checkpointing
data:
  batch_size: 32
  train_episodes: 960
  val_episodes: 64
  test_episodes: 1000
