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
    out = subprocess.run([sys.executable, "-m", "ronaf.compensation.cli.main", "--help"],
                         capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0
    assert "ronaf" in out.stdout and "info" in out.stdout
    ver = subprocess.run([sys.executable, "-m", "ronaf.compensation.cli.main", "--version"],
                         capture_output=True, text=True, cwd=ROOT)
    assert ver.returncode == 0 and ver.stdout.startswith("ronaf ")


def test_version_and_help_import_no_subcommand():
    """``ronaf --version`` and ``ronaf --help`` (a few hundred milliseconds) import none of the
    subcommands' modules nor the libraries behind them (seconds); ``ronaf plan --help`` imports the
    plan command's and not the others'."""
    probe = ("import sys\nfrom ronaf.compensation.cli.main import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit:\n"
             "    pass\nprint('\\n' + ' '.join(sorted(m for m in sys.modules if m.startswith(('ronaf.', 'numpy', 'zenoh', "
             "'scipy', 'numba', 'pinocchio', 'trimesh')))))")
    heavy = ("numpy", "zenoh", "scipy", "numba", "pinocchio", "trimesh", "ronaf.planner", "ronaf.compensation.service")
    for argv in (["--version"], ["--help"], []):
        out = subprocess.run([sys.executable, "-c", probe, *argv], capture_output=True, text=True, cwd=ROOT)
        assert out.returncode == 0, out.stderr
        mods = out.stdout.strip().splitlines()[-1].split()
        assert not [m for m in mods if m.startswith(heavy) or m.startswith("ronaf.compensation.cli.") and
                    m not in ("ronaf.compensation.cli.main", "ronaf.compensation.cli.registry")], (argv, mods)
    out = subprocess.run([sys.executable, "-c", probe, "plan", "--help"], capture_output=True, text=True, cwd=ROOT)
    mods = out.stdout.strip().splitlines()[-1].split()
    assert "ronaf.compensation.cli.plan" in mods and "ronaf.compensation.cli.service" not in mods, mods


def test_no_ruckig_intermediate_positions_anywhere():
    """The community ruckig sends problems with intermediate positions to a remote service."""
    for pkg in ("models", "planner", "compensation", "examples", "benchmarks"):
        for f in (ROOT / pkg).rglob("*.py"):
            assert not re.search(r"intermediate_positions\s*=", f.read_text()), f


# ----------------------------------------------------------------------------- the layout
PACKAGES = ("models", "planner", "compensation")
# layers, bottom up: a module may import its own layer and the ones below, never above
LAYER = {"models": 0, "planner": 1, "compensation.calibration": 2, "compensation.precomp": 2, "compensation.online": 2,
         "compensation.service": 3, "compensation.drivers": 3, "compensation.sim": 4, "compensation.dryrun": 5,
         "compensation.cli": 6, "compensation": 2}
# the simulated world's truth: only these rooms (and the tests, benchmarks and examples) may import it
SIM_IMPORTERS = ("compensation.sim", "compensation.dryrun", "compensation.cli")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            rel = f.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = f
    return out


def _imports(path: Path) -> set[str]:
    """ronaf modules a file imports (at any depth: a lazy import counts for the layers too)."""
    import ast

    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("ronaf."):
            found.add(node.module[len("ronaf."):])
            found.update(f"{node.module[len('ronaf.'):]}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name[len("ronaf."):] for a in node.names if a.name.startswith("ronaf."))
    return found


def _layer(mod: str) -> int:
    return LAYER[max((k for k in LAYER if mod == k or mod.startswith(k + ".")), key=len)]


def test_imports_point_downwards_and_form_no_cycle():
    """cli -> dryrun, service -> online, precomp, calibration -> planner -> models: no module imports
    a layer above its own, and the module graph (every import, lazy ones too) has no cycle."""
    mods = _modules()
    for mod, f in mods.items():
        for imp in _imports(f):
            target = next((m for m in (imp, imp.rsplit(".", 1)[0]) if m in mods), None)
            if target is not None:
                assert _layer(target) <= _layer(mod), f"{mod} imports {target}, a layer above it"
    graph = {}
    for mod, f in mods.items():  # every import, a lazy one inside a function too: a cycle it closes is a cycle
        deps = set()
        for imp in _imports(f):
            target = next((m for m in (imp, imp.rsplit(".", 1)[0]) if m in mods), None)
            if target is not None and target != mod and not mod.startswith(target + "."):  # not its own package
                deps.add(target)
        graph[mod] = deps
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for d in graph[m]:
            if state.get(d) == 1 and not mod_is_package_of(d, m):
                raise AssertionError(f"import cycle: {' -> '.join(stack + [m, d])}")
            if d not in state:
                visit(d, stack + [m])
        state[m] = 2

    def mod_is_package_of(pkg: str, m: str) -> bool:  # a package's __init__ importing its own submodule
        return m.startswith(pkg + ".")

    for m in graph:
        if m not in state:
            visit(m, [])


def test_only_the_dry_run_and_the_command_line_import_the_simulated_world():
    """The planner, the estimators, the corrector and the service never see the simulated world's
    truth: no module outside the dry run, the command line and the sim room itself imports it, at
    any depth (a lazy import counts too)."""
    for mod, f in _modules().items():
        if any(mod == k or mod.startswith(k + ".") for k in SIM_IMPORTERS):
            continue
        sim = sorted(i for i in _imports(f) if i == "compensation.sim" or i.startswith("compensation.sim."))
        assert not sim, f"{mod} imports the simulated world ({', '.join(sim)})"


def test_modules_and_functions_stay_small():
    """No module over 500 lines and no function over 100 lines in the packages."""
    import ast

    for mod, f in _modules().items():
        text = f.read_text()
        assert len(text.splitlines()) <= 500, f"{f.relative_to(ROOT)}: {len(text.splitlines())} lines"
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                assert n <= 100, f"{f.relative_to(ROOT)}:{node.lineno} {node.name}: {n} lines"


def test_only_the_ronaf_namespace_is_installed(tmp_path):
    """After the install the packages are ronaf.models, ronaf.planner and ronaf.compensation, with
    ronaf.__version__ the project's version; the generic top-level names are not importable (run
    from elsewhere than the repository, where the folders themselves would be found)."""
    import tomllib

    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    code = ("import importlib.util as u, ronaf, ronaf.models, ronaf.planner, ronaf.compensation; "
            "print(ronaf.__version__, [u.find_spec(m) is None for m in ('models', 'planner', 'compensation')])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] == version and "[True, True, True]" in out.stdout


def test_the_repository_speaks_to_users():
    """The README and the docs hold no paths outside the repository and no development history."""
    for f in [ROOT / "README.md", *(ROOT / "docs").glob("*.md"), ROOT / "benchmarks" / "README.md"]:
        text = f.read_text()
        assert "../" not in text, f"{f.name} points outside the repository"
        assert not re.search(r"\bsession \d+|\bissue \d+", text, re.I), f"{f.name} names development history"


def test_the_readme_stays_short():
    """The README is what a user reads first: what ronaf is, set-up, the main jobs, the figures;
    longer explanations live in docs/."""
    assert len((ROOT / "README.md").read_text().splitlines()) <= 200


def test_the_tree_passes_the_lint():
    """ruff with the project's rule sets (pyproject.toml: pycodestyle, pyflakes, import order) finds
    nothing in the packages, the tests, the examples and the benchmarks."""
    out = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", str(ROOT)], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr

