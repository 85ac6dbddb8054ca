# The three-obstacle car (configs/car_three_obstacles.yaml: 8 s, dt 0.01, Q = diag(10, 1000) on (u_θ, u_v),
# p = 1e5, σ = 0.1 on θ and v, box u_θ ∈ [−10, 10], u_v ∈ [−3, 3], the backstepping CLF of docs/theory.md §4
# with r_l = 1), six controllers on the same 1,000 held-out episodes, all measured against the three
# obstacles:
#   python -m hdsc_torch.compare --suite configs/compare/car_three_obstacles.yaml
# The hand-set rows use the config's CLF (λ = 1, speed bound 2 m/s, c = 2, d = 0.02); one more row runs the
# hand-set barriers with the paper's CLF, ½‖p − g‖² with r_l = 2 and d = −2, p = 1000 (docs/devnotes/
# closed_loop.md §3). The learned ones need `python train.py fit` (mode a) and
# `python train.py fit --config configs/car_three_obstacles_policy.yaml` (mode b, the paper's CLF) first
# (scripts/results.py runs them when their files are missing).
experiment: ../car_three_obstacles.yaml
trajectories: 1000
controllers:
  - name: clf
    label: CLF only
    set: {model.layer.barriers: []}
  - name: hocbf
    label: deterministic HOCBF + CLF (α = 4, 4)
    set:
      model.layer.barriers:
        - {kind: hocbf, function: {class: Ball, kwargs: {center: [1.0, 1.0], radius: 0.4, dims: [0, 1], safe: outside}}, relative_degree: 2, alpha: [4.0, 4.0]}
        - {kind: hocbf, function: {class: Ball, kwargs: {center: [1.0, 4.0], radius: 0.4, dims: [0, 1], safe: outside}}, relative_degree: 2, alpha: [4.0, 4.0]}
        - {kind: hocbf, function: {class: Ball, kwargs: {center: [3.0, 2.5], radius: 0.6, dims: [0, 1], safe: outside}}, relative_degree: 2, alpha: [4.0, 4.0]}
  - name: hdscbf
    label: HD-SCBF/SCLF, hand-set (γ = 10, α = 4)
  - name: hdscbf_paper_clf
    label: HD-SCBF hand-set + the paper's CLF (r_l = 2, d = −2)
    set:
      model.layer.p: 1000.0
      model.layer.lyapunov:
        function: {class: QuadraticLyapunov, kwargs: {goal: [4.0, 4.0], dims: [0, 1], weight: 0.5}}
        relative_degree: 2
        upsilon: [1.0]
        beta: [1.0]
        d: -2.0
  - name: learned
    label: HD-SCBF/SCLF, learned gains (mode a)
    layer: ../../runs/car_three_obstacles/checkpoints/safety_layer.pt
  - name: policy
    label: learned policy + learned layer (mode b, the paper's CLF)
    checkpoint: ../../runs/car_three_obstacles_policy/checkpoints  # the checkpoint fit exported
