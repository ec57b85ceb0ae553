"""The project's own rules: README commands, CI, CLI behaviour, package layering."""

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

from groundstation import cli as gs_cli
from sim_bridge import cli as sim_cli

ROOT = Path(__file__).resolve().parent.parent


def readme_commands():
    block = re.search(r"```sh\n(.*?)```", (ROOT / "README.md").read_text(), re.S).group(1)
    return [line for line in block.splitlines() if line and not line.startswith("#")]


def test_readme_opens_with_main_job_and_test_command():
    main_job, tests = readme_commands()
    assert "pip install -e ." in main_job and "corequad-sim" in main_job
    assert "pip install -e '.[test]'" in tests and tests.endswith("pytest -q")


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert readme_commands()[1] in ci


def test_readme_main_job_runs(tmp_path):
    """The README's main job, after its install step, in an empty directory."""
    main_job = readme_commands()[0]
    job = main_job.split("pip install -e . && ", 1)[1]
    bin_dir = Path(sys.executable).parent
    env = {"PATH": f"{bin_dir}:/usr/bin:/bin"}
    result = subprocess.run(job, shell=True, cwd=tmp_path, env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "tracking_error_m" in result.stdout and "cor" in result.stdout
    assert (tmp_path / "sil-demo.png").stat().st_size > 10_000


@pytest.mark.parametrize("module", [sim_cli, gs_cli])
def test_cli_help_and_version(module, capsys):
    for flag in ("--help", "--version"):
        with pytest.raises(SystemExit) as exit_:
            module.main([flag])
        assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert module.PROG in out and "0.1.0" in out


@pytest.mark.parametrize("module", [sim_cli, gs_cli])
@pytest.mark.parametrize("argv", [["no-such-command"], ["--no-such-flag"], []])
def test_cli_bad_command_line_is_one_line_exit_2(module, argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        module.main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "error" in err


def test_console_scripts_are_installed():
    for script in ("corequad-sim", "corequad-gs"):
        result = subprocess.run(
            [Path(sys.executable).parent / script, "--version"], capture_output=True, text=True
        )
        assert result.returncode == 0 and script in result.stdout


# Layering (DESIGN.md): groundstation, sim_bridge -> firmware_ref -> protocol.
FORBIDDEN = {
    "protocol": {
        "firmware_ref",
        "sim_bridge",
        "groundstation",
        "socket",
        "time",
        "serial",
        "random",
        "threading",
        "asyncio",
        "subprocess",
    },
    "firmware_ref": {
        "sim_bridge",
        "groundstation",
        "socket",
        "time",
        "serial",
        "random",
        "threading",
        "asyncio",
        "subprocess",
    },
    "groundstation": {"sim_bridge"},
}


def imported_modules(path):
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            yield node.module.split(".")[0]


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_layering(package):
    offenders = [
        f"{path.relative_to(ROOT)} imports {name}"
        for path in (ROOT / package).rglob("*.py")
        for name in imported_modules(path)
        if name in FORBIDDEN[package]
    ]
    assert offenders == []


def test_keygen_writes_a_private_key_file_and_refuses_to_overwrite(tmp_path, capsys):
    from protocol import fleet

    path = tmp_path / "fleet.key"
    assert gs_cli.main(["keygen", "--out", str(path)]) == 0
    key = fleet.parse_key_file(path.read_text())
    assert path.stat().st_mode & 0o777 == 0o600
    assert f"0x{key.fleet_id:08x}" in capsys.readouterr().out
    assert gs_cli.main(["keygen", "--out", str(path)]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--force" in err
    assert fleet.parse_key_file(path.read_text()).key == key.key  # untouched
    assert gs_cli.main(["keygen", "--out", str(path), "--force"]) == 0
    assert fleet.parse_key_file(path.read_text()).key != key.key
    assert gs_cli.main(["keygen", "--out", str(tmp_path / "no" / "dir.key")]) == 1
