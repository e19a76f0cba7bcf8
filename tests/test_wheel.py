"""The install path of a hub or a clinic server (docs/deployment.md): a wheel
built from this repository, installed into a fresh environment with the lock's
versions as constraints, runs ``jointflow --help`` and a short ``jointflow
process`` on its own (no source tree on its path)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.mcap_io import iter_messages
from tests.support import REPO

pytestmark = pytest.mark.slow

UV = Path(sys.executable).parent / "uv"


def _run(cmd: list[str | Path], cwd: Path, timeout: float = 300) -> str:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VIRTUAL_ENV", "PYTHON"))}
    env["UV_PYTHON_DOWNLOADS"] = "never"
    p = subprocess.run(
        [str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )
    assert p.returncode == 0, f"{cmd}: exit {p.returncode}\n{p.stdout}\n{p.stderr}"
    return p.stdout


def test_wheel_installs_and_processes_a_recording(tmp_path: Path) -> None:
    if not UV.is_file():
        pytest.skip(f"uv is not beside this interpreter ({UV}): install from the lock (make test)")
    dist = tmp_path / "dist"
    _run([UV, "build", "--wheel", "--out-dir", dist, REPO], cwd=tmp_path)
    (wheel,) = dist.glob("jointflow-*.whl")
    constraints = tmp_path / "constraints.txt"
    constraints.write_text(
        _run([UV, "export", "--frozen", "--no-hashes", "--no-emit-project", "--all-extras"], REPO)
    )
    env = tmp_path / "env"
    _run([UV, "venv", "--python", sys.executable, env], cwd=tmp_path)
    py = env / "bin" / "python"
    _run([UV, "pip", "install", "--python", py, "-c", constraints, wheel], cwd=tmp_path)
    jointflow = env / "bin" / "jointflow"

    # it is the installed package that runs, not this checkout
    where = _run([py, "-c", "import pipeline, apps; print(pipeline.__file__)"], cwd=tmp_path)
    assert str(env) in where, where
    assert "process" in _run([jointflow, "--help"], cwd=tmp_path)
    # the clinic's pages and scripts are package data, not only Python
    shipped = _run(
        [
            py,
            "-c",
            "import apps.clinic, pathlib; d = pathlib.Path(apps.clinic.__file__).parent;"
            "print(*sorted(p.name for p in d.rglob('*') if p.suffix in ('.html', '.css', '.js')))",
        ],
        cwd=tmp_path,
    ).split()
    assert any(n.endswith(".html") for n in shipped) and any(n.endswith(".js") for n in shipped)

    out = tmp_path / "demo"
    # 12 s: the knee's hinge is found from its data (vqf) while the camera sees it (half)
    _run([jointflow, "demo", "--duration", "12", "--quiet", "--out", out], cwd=tmp_path)
    fused = tmp_path / "fused.mcap"
    _run(
        [jointflow, "process", out / "session.mcap", "--config", out / "session.toml", "-o", fused],
        cwd=tmp_path,
    )
    topics = {m.topic for m in iter_messages(fused)}
    assert any(t.endswith("/fused") for t in topics), sorted(topics)
