"""The numbered examples run as a user runs them (``python examples/NN_*.py``), each into its own
directory, and say what they should: the checks are on the physical figures they print."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
pytestmark = pytest.mark.slow


def run(script: str, *args: str, timeout: float = 300.0) -> str:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True, cwd=ROOT,
                         env=env, timeout=timeout)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def number(pattern: str, text: str) -> float:
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in:\n{text}"
    return float(m.group(1))


def test_the_examples_are_numbered_and_each_is_run_here():
    numbered = sorted(p.name for p in EXAMPLES.glob("[0-9][0-9]_*.py"))
    assert [n[:2] for n in numbered] == [f"{k:02d}" for k in range(1, len(numbered) + 1)], numbered
    text = Path(__file__).read_text()
    assert all(f'"{n}"' in text for n in numbered), "an example the suite does not run"


def test_01_plans_the_test_bed_to_its_floor(tmp_path):
    """The test bed is 1 mm deep and the default clearance 0.1 mm: the floor the burr reaches."""
    out = run("01_plan_a_bed.py", str(tmp_path))
    assert number(r"so the floor at (-?[\d.]+) mm", out) == pytest.approx(-1.10, abs=0.011)
    assert number(r"predicted \|F\| up to ([\d.]+) N", out) <= 30.0  # the default force limit
    assert (tmp_path / "plan.png").stat().st_size > 10_000


def test_02_removes_the_model_deflection():
    """Under up to ~14 N the RX90's default joint model bends the burr by tenths of a millimetre;
    pre-compensated, by the model, what is left is below a micrometre per tenth of a millimetre."""
    out = run("02_precompensate.py")
    bent = number(r"bends up to ([\d.]+) mm", out)
    left = number(r"pre-compensated:  up to ([\d.]+) um", out) * 1e-3
    assert 0.1 < bent < 2.0 and left < 0.01 * bent


def test_03_streams_to_the_simulated_cell_and_04_reads_its_recording(tmp_path):
    """The stream runs to its end (the status seen by the example's own subscriber); the recording
    holds it: the simulated robot follows its setpoints (a stiff servo: well within a tenth of a
    degree) and the F/T force met is that of milling a shallow disc (above 1 N, below the 35 N
    limit)."""
    from tests.compensation.service.conftest import BUSY_SIM, busy_config

    # on a machine shared with other tests (the process tests among them): no real-time priority, so it
    # takes no core from theirs, and the input limits of a starved cell (those limits: test_faults.py)
    config = busy_config(tmp_path / "busy.toml")
    config.write_text(config.read_text() + "ft_stop_cycles = 250\n")
    out = run("03_stream_to_the_simulated_cell.py", str(tmp_path), "--config", str(config), *BUSY_SIM, "--no-realtime")
    assert "status: running" in out and "status: finished" in out, out
    assert (tmp_path / "plan" / "plan.npz").is_file()
    rec = run("04_read_a_recording.py", str(tmp_path / "run.mcap"))
    assert "finished" in rec and number(r"within ([\d.]+) deg of the last setpoint", rec) < 0.1
    assert 1.0 < number(r"\|F\| up to ([\d.]+) N", rec) < 35.0
    assert (tmp_path / "recording.png").is_file()


def test_05_runs_a_study_and_reads_its_table(tmp_path):
    out = run("05_run_a_study.py", str(tmp_path))
    assert "runs.csv: 8 rows, 0 failed" in out, out
    for variant in ("none", "full"):  # a shallow disc: the burr never goes millimetres astray
        assert number(rf"{variant}\s+anatomical_max_error_mm\s+median [\d.]+ mm, worst ([\d.]+) mm", out) < 1.0
