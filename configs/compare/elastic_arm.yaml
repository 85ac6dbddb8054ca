# Beyond the paper: the coupled elastic arm (configs/elastic_arm.yaml: 20 s, dt 0.01 in 6 RK4 sub-steps,
# σ = 0.05 on the motor channels, gravity, Q = I, p = 1000, torques in [−50, 50]), the pendulum's swing
# from (−π/2, 0) to (π/2, 0) while |θ1| < π (r_b = 4), six controllers on the same held-out episodes:
#   python -m hdsc_torch.compare --suite configs/compare/elastic_arm.yaml
# The HOCBF's α_2 = 8: with α = 1 throughout x0 is outside its domain (ψ_3(x0) = −279, gravity), and
# `propose_gains(HOCBFTower(…), x0, margin=0.1)` asks for α_2 ≥ 7.39 (the stochastic tower is admissible at
# γ = α = 1: ψ(x0) = 7.40, 7.40, 7.42, 7.44).
experiment: ../elastic_arm.yaml
trajectories: 1000
controllers:
  - name: clf
    label: CLF only (d = 1)
    set: {model.layer.barriers: []}
  - name: hocbf
    label: deterministic HOCBF + CLF (α = 1, 1, 8, 1; d = 1)
    set:
      model.layer.barriers:
        - {kind: hocbf, function: {class: Ball, kwargs: {center: [0.0], radius: 3.141592653589793, dims: [0], safe: inside}}, relative_degree: 4, alpha: [1.0, 1.0, 8.0, 1.0]}
  - name: hdscbf
    label: HD-SCBF/SCLF, hand-set (γ = α = 1; d = 1)
    set: {}
  - name: learned
    label: HD-SCBF/SCLF, learned gains (mode a; trained on 10 s)
    layer: ../../runs/elastic_arm_learn/checkpoints/safety_layer.pt
  - name: policy
    label: learned policy + learned layer (mode b; trained on 10 s)
    checkpoint: ../../runs/elastic_arm_policy/checkpoints  # the checkpoint fit exported
  - name: paper_d
    label: HD-SCBF/SCLF, the paper's d = 1000
    set: {model.layer.lyapunov.d: 1000.0}
