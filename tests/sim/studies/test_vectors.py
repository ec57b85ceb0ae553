"""corequad-sim vectors: the golden files are complete enough to replay.

Each replay rebuilds the algorithm, overwrites its derived constants with the file's
``config`` (so a missing or wrong constant shows), feeds the ``in`` rows and compares the
``out`` rows; the fixed-point core's rows are replayed through the compiled C twin.
"""

import ctypes
import json

import pytest

from firmware_ref import estimation as est
from firmware_ref.control import Pid
from firmware_ref.mixer import mix
from firmware_ref.params import Params
from sim_bridge import cli
from sim_bridge.studies.vectors import ALGORITHMS, write_vectors


@pytest.fixture(scope="module")
def vectors(tmp_path_factory):
    out = tmp_path_factory.mktemp("vectors")
    write_vectors(out, steps=1500, seed=7)
    return {p.stem: json.loads(p.read_text()) for p in out.glob("*.json")}


def test_every_algorithm_has_a_file_with_the_documented_keys(vectors):
    assert set(vectors) == set(ALGORITHMS)
    for data in vectors.values():
        assert set(data) == {
            "format",
            "algorithm",
            "module",
            "description",
            "q_format",
            "config",
            "inputs",
            "outputs",
            "steps",
        }
        assert data["steps"] and all(len(s["out"]) == len(data["outputs"]) for s in data["steps"])


def test_same_seed_same_files(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_vectors(a, steps=200, seed=3)
    write_vectors(b, steps=200, seed=3)
    for path in a.iterdir():
        assert path.read_bytes() == (b / path.name).read_bytes()


def _replay(obj, config, steps, call, *, prefix="_"):
    for name, value in config.items():
        attr = name if hasattr(obj, name) else prefix + name
        assert hasattr(obj, attr), name
        setattr(obj, attr, value)
    for step in steps:
        assert call(obj, step["in"]) == step["out"]


def test_pid_replays(vectors):
    d = vectors["pid"]
    pid = Pid(1.0, 0.0, 0.0, 10_000, 1.0)  # any gains: the file's constants replace them
    _replay(pid, d["config"], d["steps"], lambda o, i: [o.update(*i), o.integ, o.d])


def test_filters_replay(vectors):
    p = Params()
    cases = {
        "complementary": (
            est.ComplementaryAttitude(p, 1000),
            lambda o, i: [*o.update(*i), o.yaw_rate],
        ),
        "altitude": (est.AltitudeFilter(p, 1000), lambda o, i: list(o.update(*i))),
        "position": (est.PositionAxis(p, 10_000), lambda o, i: list(o.update(*i))),
        "lowpass": (est.LowPass(1.0, 1000), lambda o, i: [o.update(*i)]),
        "heading": (
            est.HeadingFilter(p, 1000),
            lambda o, i: [o.update(i[0], i[1], i[2], None if i[3] is None else tuple(i[3]))],
        ),
    }
    for name, (obj, call) in cases.items():
        d = vectors[name]
        config = dict(d["config"])
        config.pop("cos_min", None)
        if name == "position":  # the history length follows the delay
            obj = est.PositionAxis(p, 10_000, delay_us=config["delay"] * 10_000)
        _replay(obj, config, d["steps"], call)


def test_mixer_replays(vectors):
    assert all(list(mix(*s["in"])) == s["out"] for s in vectors["mixer"]["steps"])


def test_tick_covers_takeoff_and_goto(vectors):
    rows = vectors["tick"]["steps"]
    modes = {r["out"][1] for r in rows}
    assert {0, 1, 2, 3, 4} <= modes  # disarmed, armed, take-off, hold, goto
    assert any(r["out"][2] > 0 for r in rows)


def test_fixed_core_rows_replay_through_the_c_twin(vectors, libfixed_c):
    c = libfixed_c
    arity = {}
    for step in vectors["fixed"]["steps"]:
        op, *args = step["in"]
        fn = getattr(c, "fx_" + op)
        if op not in arity:
            fn.argtypes, fn.restype = [ctypes.c_int32] * len(args), ctypes.c_int32
            arity[op] = len(args)
        assert fn(*args) == step["out"][0], step
    assert len(arity) == 11


def test_cli_writes_and_reports(tmp_path, capsys):
    assert cli.main(["vectors", "--out", str(tmp_path / "v"), "--steps", "50"]) == 0
    assert "pid.json" in capsys.readouterr().out
    assert (tmp_path / "v" / "README.md").read_text().startswith("# corequad golden vectors")
    (tmp_path / "file").write_text("")
    assert cli.main(["vectors", "--out", str(tmp_path / "file" / "v")]) == 1
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as exit_:
        cli.main(["vectors", "--out", str(tmp_path), "--steps", "0"])
    assert exit_.value.code == 2
