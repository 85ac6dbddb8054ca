"""The README's Python examples run as written (in order, in one namespace)."""

import re
from pathlib import Path

README = Path(__file__).parent.parent / "README.md"


def test_readme_python_blocks_run(tmp_path, monkeypatch):
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) >= 4
    monkeypatch.chdir(tmp_path)  # the examples write files
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(README), "exec"), namespace)
    model = namespace["SafePolicy"]()
    u = model(namespace["x"])
    assert u.shape == (1, 2)
    assert namespace["res"].feasible.shape == (1,)
    assert namespace["roll"].x.shape == (51, 8, 4) and namespace["metrics"].trajectories == 8
