"""``corequad-sim report thesis --quick``: the page's structure, its numbers as printed, and
every run's configuration pinned (issue 14 §5)."""

import re

from sim_bridge import cli
from sim_bridge.studies.report import Run, report_runs

SECTIONS = [
    "# Thesis reproduction: the simulation results of chapter 4",
    "## Summary",
    "## Square path (thesis figures 4.6–4.7)",
    "## The impact at 2 m/s (thesis figures 4.10–4.11)",
    "## CoR over 0.5–5 m/s (thesis figures 4.12, 4.20)",
    "## The calibrated set: D fitted on level impacts",
    "## RK4 at 1 kHz against a stiff variable-step solver (the thesis's ode15s)",
    "## Departures from the thesis, each with the run that shows its effect",
]


def test_the_quick_report_writes_the_page_it_prints(tmp_path, capsys):
    out = tmp_path / "results.md"
    assert cli.main(["report", "thesis", "--quick", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    page = out.read_text(encoding="utf-8")
    assert printed == page
    headings = [line for line in page.splitlines() if line.startswith("#")]
    assert headings == SECTIONS
    assert re.search(r"at commit ([0-9a-f]{12}|unknown)", page)
    assert "quick mode" in page
    # the summary's square row: a number in metres and a verdict against the thesis's 0.2314
    row = next(line for line in page.splitlines() if line.startswith("| square path"))
    assert re.search(r"\| 0\.2314 m \| \d\.\d{4} m \| (meets|misses by [+-]\d\.\d{4} m) \|", row)
    # every metric table has rows of numbers, and each number a definition nearby
    assert "**distance to the path**" in page and "**distance to the setpoint**" in page
    assert re.search(r"\| 2 \| \d\.\d{3} \| -?\d\.\d \| 0\.\d{4} \| \d+\.\d \|", page)
    assert re.search(r"\| calibrated \| 2 \| 0 \| 0\.\d{5} \| 0\.\d{5} \|", page)
    assert "D = " in page and "rms residual" in page


def test_every_run_pins_its_configuration():
    runs = report_runs(quick=False)
    assert len({r.key for r in runs}) == len(runs)
    for r in runs:
        text = r.describe()
        for flag in ("--sensors", "--fc", "--seed", "--contact-set", "--contact-variant"):
            assert flag in text, (r.key, text)
        assert "plant.model=" in text
    thesis = next(r for r in runs if r.key == "square_thesis_plant")
    assert "plant.model=thesis" in thesis.describe()
    assert Run("x", "wall", 5.0).settings == {"plant.model": "rigid"}
