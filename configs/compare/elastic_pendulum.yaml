# The paper's two-link elastic pendulum (configs/elastic_pendulum.yaml: 60 s, dt 0.01 in 4 RK4 sub-steps,
# σ = 0.05 on the motor channels, Q = I, p = 1000, torques in [−50, 50]), swinging (θ1, θ2) from (−π/2, 0)
# to (π/2, 0) while |θ1| < π (h = π² − θ1², r_b = 4), six controllers on the same held-out episodes:
#   python -m hdsc_torch.compare --suite configs/compare/elastic_pendulum.yaml
# d = 1 makes the CLF ask for progress (with the paper's d = 1000 the row is inactive and the pendulum
# stays at rest: the last controller); where the Lyapunov tower leaves its domain the QP stays closest
# to u_ref = 0 (`lyapunov_fallback: reference`, docs/devnotes/closed_loop.md §5).
experiment: ../elastic_pendulum.yaml
trajectories: 1000
controllers:
  - name: clf
    label: CLF only (d = 1)
    set: {model.layer.barriers: [], model.layer.lyapunov.d: 1.0, model.layer.lyapunov_fallback: reference}
  - name: hocbf
    label: deterministic HOCBF + CLF (α = 1; d = 1)
    set:
      model.layer.lyapunov.d: 1.0
      model.layer.lyapunov_fallback: reference
      model.layer.barriers:
        - {kind: hocbf, function: {class: Ball, kwargs: {center: [0.0], radius: 3.141592653589793, dims: [0], safe: inside}}, relative_degree: 4, alpha: [1.0, 1.0, 1.0, 1.0]}
  - name: hdscbf
    label: HD-SCBF/SCLF, hand-set (γ = α = 1; d = 1)
    set: {model.layer.lyapunov.d: 1.0, model.layer.lyapunov_fallback: reference}
  - name: learned
    label: HD-SCBF/SCLF, learned gains (mode a; trained on 20 s)
    layer: ../../runs/elastic_pendulum_learn/checkpoints/safety_layer.pt
  - name: policy
    label: learned policy + learned layer (mode b; trained on 10 s)
    checkpoint: ../../runs/elastic_pendulum_policy/checkpoints  # the checkpoint fit exported
  - name: paper
    label: HD-SCBF/SCLF, the paper's d = 1000
    set: {}
