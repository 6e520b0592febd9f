"""The two README commands are what CI runs; the command line answers --help and --version."""

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_setup_commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Set up", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, re.S)
    assert block, "README has no bash block under 'Set up'"
    return [line.strip() for line in block.group(1).splitlines() if line.strip() and not line.startswith("#")]


def test_readme_has_exactly_install_and_test_command():
    cmds = readme_setup_commands()
    assert len(cmds) == 2
    assert cmds[0].startswith("pip install")
    assert cmds[1].split()[0] == "pytest"


def test_ci_runs_the_readme_commands_verbatim_in_a_fresh_venv():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    body = [line.strip() for line in ci if line.strip() and not line.strip().startswith("#")]
    assert "set -euo pipefail" in body
    assert any(line.startswith("python3 -m venv") for line in body)
    install, test = readme_setup_commands()
    assert install in body and test in body
    assert body.index(install) < body.index(test)
    assert body[-1] == test


def test_cli_help_and_version():
    out = subprocess.run([sys.executable, "-m", "ronaf.compensation.cli.main", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0
    assert "ronaf" in out.stdout and "info" in out.stdout
    ver = subprocess.run([sys.executable, "-m", "ronaf.compensation.cli.main", "--version"], capture_output=True, text=True, cwd=ROOT)
    assert ver.returncode == 0 and ver.stdout.startswith("ronaf ")


def test_no_ruckig_intermediate_positions_anywhere():
    """The community ruckig sends problems with intermediate positions to a remote service."""
    for pkg in ("models", "planner", "compensation", "examples", "benchmarks"):
        for f in (ROOT / pkg).rglob("*.py"):
            assert not re.search(r"intermediate_positions\s*=", f.read_text()), f
