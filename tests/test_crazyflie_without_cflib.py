"""``sqp-formation fly`` where cflib cannot be imported: one line, and nothing made."""

import os
import sys
from pathlib import Path

from tests import processes

ROOT = Path(__file__).resolve().parents[1]


def test_fly_without_cflib_is_one_line_and_makes_no_cache_directory(tmp_path):
    """cflib is checked before the TOC cache's directory is made (it was made first, and
    left behind empty)."""
    stub = tmp_path / "stub" / "cflib"
    stub.mkdir(parents=True)
    (stub / "__init__.py").write_text("raise ModuleNotFoundError(\"No module named 'cflib'\")\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(stub.parent), str(ROOT)])}
    cache = tmp_path / "cache" / "cflib"
    swarm = ROOT / "sims" / "crazyflies" / "virtual4.yaml"
    argv = [sys.executable, "-m", "sims.console", "fly", "swap4", "--crazyflies", str(swarm)]
    out = processes.run([*argv, "--cache", str(cache)], timeout=120, cwd=tmp_path, env=env)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "crazyflie: flying needs cflib" in lines[0], out.stderr
    assert not (tmp_path / "cache").exists()
