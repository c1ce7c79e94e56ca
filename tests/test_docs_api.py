"""docs/api.md is a walk-through of the public API: its code blocks must run as written."""

from __future__ import annotations

import os
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_api_walkthrough_runs(tmp_path, monkeypatch):
    text = (REPO / "docs" / "api.md").read_text()
    code = "\n".join(re.findall(r"```python\n(.*?)```", text, re.S))
    assert "robust_quality(" in code and "ferrari_canny_l1(" in code and "stable_poses(" in code
    monkeypatch.chdir(REPO)
    # The walk-through writes its dataset to data/out; send it to a temporary folder.
    code = code.replace('"data/out"', repr(str(tmp_path / "out")))
    namespace: dict = {}
    exec(compile(code, "docs/api.md", "exec"), namespace)
    assert namespace["images"].shape[1:] == (32, 32)
    assert namespace["robust"].shape == (len(namespace["grasps"]),)
    assert namespace["manifest"]["totals"]["datapoints"] > 0
    assert namespace["report"].ok
    assert os.path.isdir(tmp_path / "out" / "shards")
