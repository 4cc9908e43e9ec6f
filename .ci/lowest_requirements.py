"""The project's direct requirements (core + the test extra) without torch, for `uv pip compile
--resolution lowest-direct`: torch is the CPU wheel installed by name, the rest resolve at their lower bounds."""

import tomllib
from pathlib import Path

project = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())["project"]
print("\n".join(d for d in project["dependencies"] + project["optional-dependencies"]["test"] if not d.startswith("torch")))
