"""hdsc_torch command line: learn a safety layer through closed-loop rollouts (LightningCLI).

    python train.py fit                                   # the default: configs/car_three_obstacles.yaml
    python train.py fit --config configs/smoke.yaml       # seconds, for a first look (CI runs it)
    python train.py fit --config configs/<name>.yaml --ckpt_path last      # resume a run
    python train.py test --config configs/<name>.yaml --ckpt_path last     # held-out evaluation
    python train.py fit --help                            # every option; --print_config shows the config

See `hdsc_torch.cli` for the config sections and the outputs. The evaluation of a configured layer without
training is `python -m hdsc_torch.evaluate --config configs/<name>.yaml`.
"""

from hdsc_torch.cli import main

if __name__ == "__main__":
    main()
