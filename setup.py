"""Build hook: ship the configs with the package.

`configs/` (the checkout's top level, where users and the docs find them) is copied into the built package
as `hdsc_torch/configs/`, so that an installed (non-editable) `hdsc-train fit` finds its built-in default
(`hdsc_torch.cli.default_config`). Everything else is in pyproject.toml.
"""

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildWithConfigs(build_py):
    def run(self) -> None:
        super().run()
        source = Path(__file__).resolve().parent / "configs"
        target = Path(self.build_lib) / "hdsc_torch" / "configs"
        for path in sorted(source.rglob("*.yaml")):
            out = target / path.relative_to(source)
            out.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, out)


setup(cmdclass={"build_py": BuildWithConfigs})
