"""The CoR sweep and the contact fit: speed ranges, CSV, determinism across worker counts,
the progress bar, identifiability of D, the shipped calibrated set, the CLI's errors."""

from __future__ import annotations

import csv
import io
import json

import pytest

from sim_bridge import cli
from sim_bridge.studies.fit import FitError, fit_contact, parse_fit, write_calibrated
from sim_bridge.studies.sweep import (
    CSV_COLUMNS,
    Progress,
    WallJob,
    parse_speeds,
    run_jobs,
    run_wall,
    sweep_cor,
)
from sim_bridge.world.contact import (
    CALIBRATED_FILE,
    CONTACT_SETS,
    PLACEHOLDER_CALIBRATED,
    load_contact_set,
)

# ---------------------------------------------------------------- speed lists


def test_speed_ranges_include_their_stop():
    assert parse_speeds("0.5:5:0.5") == [0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0]
    assert parse_speeds("2:5:0.5") == [2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0]
    assert parse_speeds("0.1:0.3:0.1") == [0.1, 0.2, 0.3]  # not lost to 0.30000000000000004
    assert parse_speeds("1:2:0.3") == [1.0, 1.3, 1.6, 1.9]  # a stop between the steps
    assert parse_speeds(" 1.5, 3 ") == [1.5, 3.0]
    assert parse_speeds("4") == [4.0]


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("5:1:1", "below START"),
        ("1:2:0", "STEP must be > 0"),
        ("1:2:-0.5", "STEP must be > 0"),
        ("1:2", "START:STOP:STEP"),
        ("1:x:1", "not a number"),
        ("", "empty"),
        ("2,2", "twice"),
        ("0:1:0.5", "outside 0.1..12"),  # the wall scenario's own range
        ("1,20", "outside 0.1..12"),
        ("nan", "not finite"),
        ("0.1:12:0.01", "at most 200"),
    ],
)
def test_bad_speed_lists_are_refused(text, why):
    with pytest.raises(ValueError, match=why):
        parse_speeds(text)


# ---------------------------------------------------------------- progress bar


def test_progress_on_a_pipe_writes_a_few_plain_lines():
    out = io.StringIO()
    bar = Progress(100, "sweep cor", stream=out).start()
    for _ in range(100):
        bar.update()
    bar.close()
    text = out.getvalue()
    assert "\r" not in text and "\x1b" not in text
    lines = text.splitlines()
    assert text.endswith("\n") and 5 <= len(lines) <= 11
    assert lines[-1].startswith("sweep cor [" + "#" * 30 + "] 100/100")


def test_progress_on_a_terminal_redraws_one_line():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    out = Tty()
    bar = Progress(4, "fit", stream=out, width=8).start()
    for _ in range(4):
        bar.update()
    bar.close()
    text = out.getvalue()
    assert text.count("\r") == 5 and text.count("\n") == 1 and text.endswith("\n")
    assert "\r" + "fit [####----] 2/4" in text


def test_progress_survives_a_closed_stream():
    out = io.StringIO()
    bar = Progress(3, "sweep", stream=out)
    out.close()
    bar.update()  # ValueError: I/O operation on closed file, swallowed
    bar.close()
    assert not bar.enabled and bar.done == 1


# ---------------------------------------------------------------- the sweep


def _read_csv(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


SPEEDS = [1.5, 2.0]


@pytest.fixture(scope="module")
def sweep_rows():
    return sweep_cor(SPEEDS, workers=1)


def test_sweep_csv_and_determinism_across_worker_counts(sweep_rows, tmp_path, capsys):
    """The same speeds in this process (1 worker) and through the CLI on 2 workers: the
    same rows, the issue's CSV columns, and a progress bar on stderr that is plain lines
    (capsys is no terminal)."""
    speeds, rows = SPEEDS, sweep_rows
    for r in rows:
        assert r["error"] is None and r["note"] is None
        assert r["contact_start_x_m"] == pytest.approx(9.88, abs=0.005)  # thesis: 9.88 m
        assert 0.0 < r["cor"] < 1.0 and r["impact_speed_mps"] > 0.5
    path = tmp_path / "cor.csv"
    plot = tmp_path / "cor.png"
    speeds_arg = ",".join(f"{v:g}" for v in speeds)
    rc = cli.main(
        ["sweep", "cor", "--speeds", speeds_arg, "--workers", "2", "--csv", str(path),
         "--plot", str(plot)]
    )  # fmt: skip
    out, err = capsys.readouterr()
    assert rc == 0
    table = _read_csv(path)
    assert tuple(table[0]) == CSV_COLUMNS
    assert CSV_COLUMNS[:6] == (
        "speed_mps", "cor", "contact_start_x_m", "impact_duration_s",
        "peak_contact_force_n", "control_kept",
    )  # fmt: skip
    expected = [[cell(r[c]) for c in CSV_COLUMNS] for r in rows]
    assert table[1:] == expected
    assert plot.stat().st_size > 10_000
    assert "\r" not in err and err.count("sweep cor [") >= 2 and "2/2" in err
    assert f"wrote {path}" in out


def test_a_diverged_run_is_recovered_from_shorter_runs(sweep_rows, monkeypatch):
    """A full run that diverges (here made to, at 2 m/s, where it does not) is flown again
    in pieces (the first touch against a ghost wall, the impact, the kept window) and gives
    the full run's metrics, with a note."""
    from sim_bridge.runs import sil

    real_run = sil.run

    def diverging(config):
        if config.duration_s is None and "contact.K" not in config.overrides:
            raise ValueError("math domain error")
        return real_run(config)

    monkeypatch.setattr(sil, "run", diverging)
    row = run_wall(WallJob(2.0))
    full = sweep_rows[1]
    assert row["error"] is None and "diverged (ValueError: math domain error)" in row["note"]
    for key in (
        "cor",
        "contact_start_x_m",
        "impact_duration_s",
        "peak_contact_force_n",
        "impact_speed_mps",
        "approach_pitch_deg",
        "control_kept",
        "contact_end_s",
    ):
        assert row[key] == full[key], key  # fmt: skip
    assert full["control_kept"] is True


def cell(value):
    if value is None:
        return ""
    return f"{value:.10g}" if isinstance(value, float) else str(value)


def test_sweep_refuses_unknown_sets_before_flying():
    with pytest.raises(ValueError, match="unknown contact set 'soft'"):
        sweep_cor([2.0], contact_sets=["soft"], workers=1)
    with pytest.raises(ValueError, match="unknown parameter 'nonsense'"):
        sweep_cor([2.0], overrides={"nonsense": 1}, workers=1)


# ---------------------------------------------------------------- the fit


def test_fit_recovers_a_known_damping_from_the_model_s_own_cor(tmp_path):
    """Identifiability: CoR data made by full wall runs at D = 4 (table 4.6 otherwise,
    exact sensors) are fitted from the thesis's D = 8 back to 4; the windowed runs of the
    fit reproduce the full runs' CoR, so the residuals vanish."""
    d_true, speeds = 4.0, [2.0, 3.0]
    jobs = [
        WallJob(v, contact_set="thesis", sensors="truth", overrides=(("contact.D", d_true),))
        for v in speeds
    ]
    full = run_jobs(run_wall, jobs, workers=2)
    assert all(r["note"] is None for r in full)  # full runs, not recovered ones
    data = [r["cor"] for r in full]
    assert data[0] != data[1]
    lines = []
    result = fit_contact(data, speeds, base_set="thesis", sensors="truth", workers=2,
                         log=lines.append)  # fmt: skip
    assert result.values["D"] == pytest.approx(d_true, abs=0.03)
    assert max(abs(r) for r in result.residuals) < 2e-3
    assert result.sigma["D"] is not None and result.sigma["D"] < 0.05
    assert result.params == CONTACT_SETS["thesis"].replace(D=result.values["D"])
    assert result.success and len(lines) == result.evaluations >= 3, lines
    # the record round-trips through the file CONTACT_SETS loads
    path = write_calibrated(result, tmp_path / "cal.json", command="test")
    assert load_contact_set(path) == result.params
    record = json.loads(path.read_text())
    assert record["fit"]["fitted"] == ["D"] and record["provenance"]["command"] == "test"
    assert record["fit"]["residuals"] == result.residuals


def test_fit_arguments_are_checked_before_flying():
    assert parse_fit("n,D") == ("D", "n")
    with pytest.raises(ValueError, match="'X'"):
        parse_fit("D,X")
    with pytest.raises(ValueError, match="twice"):
        parse_fit("D,D")
    with pytest.raises(FitError, match="2 measured CoR values for 3 speeds"):
        fit_contact([0.5, 0.6], [2.0, 3.0, 4.0])
    with pytest.raises(FitError, match=r"outside 0\.\.1"):
        fit_contact(1.2, [2.0])
    with pytest.raises(FitError, match="not fitted"):
        fit_contact(0.5, [2.0], start={"K": 1e4})


def test_the_shipped_calibrated_set_is_the_fit_it_records():
    """``CONTACT_SETS["calibrated"]`` is the shipped fit to 0.556, and the model still gives
    the CoR the record holds (if not, the model changed: rerun the record's command)."""
    record = json.loads(CALIBRATED_FILE.read_text())
    cal = CONTACT_SETS["calibrated"]
    assert cal == load_contact_set(CALIBRATED_FILE) and cal != PLACEHOLDER_CALIBRATED
    fit = record["fit"]
    assert fit["fitted"] == ["D"] and fit["target_cor"] == [0.556] * 7
    assert fit["speeds_mps"] == [2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0]
    assert fit["values"]["D"] == cal.D and (cal.K, cal.n) == (1.8e4, 2.0)
    for c, t, r in zip(fit["model_cor"], fit["target_cor"], fit["residuals"], strict=True):
        assert c - t == pytest.approx(r, abs=1e-6)
    i = fit["speeds_mps"].index(3.5)
    now = run_wall(WallJob(3.5, seed=fit["seed"], sensors=fit["sensors"]))
    assert now["error"] is None and now["cor"] == pytest.approx(fit["model_cor"][i], abs=0.01)


# ---------------------------------------------------------------- CLI errors


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["sweep", "cor", "--speeds", "5:1:0.5"], "STOP is below START"),
        (["sweep", "cor", "--speeds", "1:2:0"], "STEP must be > 0"),
        (["sweep", "cor", "--speeds", "0.5:50:0.5"], "outside 0.1..12"),
        (["sweep", "cor", "--contact-set", "soft"], "unknown contact set 'soft'"),
        (["sweep", "cor", "--contact-variant", "listing"], "unknown contact variant"),
        (["sweep", "cor", "--workers", "0"], "0 is not at least 1"),
        (["sweep", "speed"], "invalid choice"),
        (["fit", "contact", "--speeds", "2:5:0.5"], "required: --cor"),
        (["fit", "contact", "--cor", "0.556", "--fit", "D,mu"], "fit parameter 'mu'"),
        (["fit", "contact", "--cor", "1.5"], "outside 0..1"),
        (["fit", "contact", "--cor", "0.5,0.6", "--speeds", "2,3,4"], "2 values for 3 speeds"),
        (["fit", "contact", "--cor", "0.5", "--contact-set", "soft"], "invalid choice"),
    ],
)
def test_bad_command_lines_exit_2_with_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_a_failing_sweep_job_exits_1_with_one_line(capsys):
    rc = cli.main(["sweep", "cor", "--speeds", "2", "--set", "nonsense=1", "--no-plot"])
    err = capsys.readouterr().err
    assert rc == 1 and err.count("\n") == 1
    assert err.startswith("corequad-sim: error: unknown parameter 'nonsense'")
