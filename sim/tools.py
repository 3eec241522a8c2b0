"""Where SUMO's binaries and tools are, and running them with clear errors."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def sumo_home() -> Path:
    try:
        import sumo  # the eclipse-sumo wheel; importing it sets SUMO_HOME
    except ImportError:
        raise SystemExit("scenario generation needs SUMO: pip install -e '.[sim]'") from None
    return Path(sumo.SUMO_HOME)


def binary(name: str) -> str:
    return str(sumo_home() / "bin" / name)


def tool(name: str) -> list[str]:
    return [sys.executable, str(sumo_home() / "tools" / name)]


class SimulatorCrash(RuntimeError):
    """SUMO failed inside a simulation whose input it accepted (killed by a signal, or stopped by an internal error)."""


def run(command: list[str], cwd: Path) -> None:
    """Run a SUMO program; on failure raise with the end of its output (SimulatorCrash if it crashed)."""
    env = dict(os.environ, SUMO_HOME=str(sumo_home()))
    result = subprocess.run(command, cwd=cwd, capture_output=True, text=True, env=env)
    if result.returncode != 0:
        tail = (result.stderr or result.stdout).strip().splitlines()[-5:]
        program = Path(command[1] if command[0] == sys.executable else command[0]).name
        if result.returncode < 0:
            raise SimulatorCrash(f"{program} was killed by signal {-result.returncode}: " + " | ".join(tail))
        raise RuntimeError(f"{program} failed: " + " | ".join(tail))
