import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import refused

from stage_env.cli import main
from stage_env.design import default_params


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_tasks(capsys):
    code, out, _ = run(capsys, "tasks")
    assert code == 0 and "circle-200hz" in out and "square" in out


def test_evaluate_json(capsys):
    code, out, _ = run(capsys, "evaluate", "circle-200hz", "--scheme", "ilc", "--iterations",
                       "3", "--seeds", "0,1", "--json")
    assert code == 0
    d = json.loads(out)
    for k in ("task", "scheme", "iterations", "seeds", "history", "final", "noise_floor_um",
              "diverged"):
        assert k in d
    assert len(d["history"]) == 4 and d["seeds"] == [0, 1]
    assert set(d["final"]) >= {"contour_rms_um", "contour_max_um", "contour_rms_measured_um",
                               "tracking_rms_um"}
    assert len(d["final"]["tracking_rms_um"]) == 2


def test_evaluate_with_gains_file(capsys, tmp_path):
    from stage_env.gains import GainSet

    p = tmp_path / "g.json"
    GainSet(kp=(1.0, 1.0)).to_json(p)
    code, out, _ = run(capsys, "evaluate", "square", "--gains", str(p), "--iterations", "1",
                       "--seeds", "0")
    assert code == 0 and "true contour error" in out


def test_analyze_json(capsys):
    code, out, _ = run(capsys, "analyze", "circle-200hz", "--scheme", "ilc+nlccilc", "--json")
    d = json.loads(out)
    assert code == 0
    for k in ("rho", "rho_upper_gain", "norm2", "norm2_robust", "freq_bound", "size"):
        assert k in d
    assert d["size"] == 1000 and d["route"] == "matrix-free"  # auto: Arnoldi resolved it


@pytest.mark.parametrize(
    "argv,match",
    [
        (["evaluate", "circle-9hz"], "unknown task 'circle-9hz'"),
        (["evaluate", "circle-200hz", "--scheme", "lqr"], "unknown scheme 'lqr'"),
        (["evaluate", "circle-200hz", "--seeds", "a,b"], "--seeds"),
        (["evaluate", "circle-200hz", "--iterations", "-3"], ">= 0"),
        (["analyze", "circle-200hz", "--gains", "/nonexistent.json"], "does not exist"),
        (["leaderboard", "--budgets", "rl"], "METHOD=N"),
        (["leaderboard", "--budgets", "rl=-5"], "--budgets"),
        (["leaderboard", "--budgets", "lqr=100"], "lqr is not a tuner"),
        (["paper", "--tuner", "lqr"], "--tuner"),
    ],
)
def test_errors_are_one_line(capsys, argv, match):
    with pytest.raises(SystemExit) as exc:
        raise SystemExit(main(argv))
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("stage-ilc: error:")
    assert __import__("re").search(match, err)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


@pytest.mark.parametrize(
    "gains,match",
    [
        ('{"kp": [NaN, 1], "kd": [0, 0], "kp_eps": 0, "kd_eps": 0, "alpha": 0, "delta_um": 0, '
         '"q_cutoff_hz": 1000, "q_order": 2}', "finite"),
        ('{"kp": [-1, 1], "kd": [0, 0], "kp_eps": 0, "kd_eps": 0, "alpha": 0, "delta_um": 0, '
         '"q_cutoff_hz": 1000, "q_order": 2}', ">= 0"),
        ('{"kp": [1, 1], "kd": [0, 0], "kp_eps": 0, "kd_eps": 0, "alpha": 0, "delta_um": 0, '
         '"q_cutoff_hz": 10000, "q_order": 2}', "Nyquist"),
    ],
)
def test_bad_gain_files(capsys, tmp_path, gains, match):
    p = _write(tmp_path, "g.json", gains)
    code = main(["evaluate", "circle-200hz", "--gains", p, "--iterations", "1"])
    err = capsys.readouterr().err
    assert code == 2 and match in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize(
    "toml,match",
    [
        ('[trajectory]\nkind = "circle"\nperiods = 0\n', "periods"),
        ('[trajectory]\nradius = 5.0\n', "unknown key"),
        ('[trajectory]\nradius_um = "five"\n', "radius_um"),
        ('[trajectory\n', "invalid TOML"),
        ('[uncertainty]\nrelative_error = -0.1\n', "uncertainty.relative_error must be >= 0"),
        ('[uncertainty]\nmode_hz = 2000.0\n', "unknown key(s) in [uncertainty]: mode_hz"),
        ('[uncertainty]\ngain_range = [1.1, 1.2]\n', "uncertainty.gain_range must be [low, high]"),
        ('[uncertainty]\nmode_damping = 0.0\n', "uncertainty.mode_damping must lie in (0, 1)"),
        ('[uncertainty]\nmode_min_hz = "high"\n', "uncertainty.mode_min_hz must be a finite number"),
        ('[uncertainty]\ncoupling = nan\n', "uncertainty.coupling must be a finite number"),
        ('uncertainty = 0.2\n', "[uncertainty] must be a table"),
    ],
)
def test_bad_toml(capsys, tmp_path, toml, match):
    p = _write(tmp_path, "t.toml", toml)
    code = main(["evaluate", p, "--iterations", "1"])
    err = capsys.readouterr().err
    assert code == 2 and match in err and len(err.strip().splitlines()) == 1


def test_console_script_has_no_traceback():
    r = subprocess.run([sys.executable, "-m", "stage_env.cli", "evaluate", "nope"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and "unknown task 'nope'" in r.stderr


def test_paper_writes_its_outputs_and_the_tuned_alike_table(tmp_path, monkeypatch):
    """``run_paper`` writes every output (and no temporary file), its table of 3 tasks x the
    paper's 4 schemes and the 2 reference laws and its 4 findings; the tuned-alike runs give
    every scheme's gains (and the reference laws' weights) from the tuners, and the tables and
    the findings for them beside the defaults'. Tuned here to the defaults (a stand-in tuner
    that returns them), so the two score tables must agree."""
    import benchmarks.paper as paper

    def defaults(out, method, budget, progress, retune=False):
        from stage_env.tasks import load_task

        return {(t, s): default_params(load_task(t), s).replace(
                    tuning={"method": method, "budget_trials": 1})
                for t in paper.TASKS for s in ("ilc", "ilc+ccilc", "ilc+nlccilc", "noilc", "ccnoilc")}

    monkeypatch.setattr(paper, "tune_alike", defaults)
    doc = paper.run_paper(tmp_path, iterations=2, seeds=(0,), tuner="random")
    for f in ("paper.md", "paper.csv", "paper.json", "paper_circle-200hz.png",
              "paper_iterations.png"):
        assert (tmp_path / f).stat().st_size > 0
    assert not list(tmp_path.glob("*.tmp"))
    assert len(doc["table"]) == 18 and len(doc["findings"]) == 4
    assert json.loads((tmp_path / "paper.json").read_text())["table"] == doc["table"]
    tuned = doc["tuned_alike"]
    assert len(tuned["table"]) == 18 and len(tuned["findings"]) == 4 and len(tuned["gains"]) == 15
    assert tuned["score_table"] == doc["score_table"] and tuned["method"] == "random"
    assert tuned["weights_method"] == "random"
    assert "Tuned alike" in (tmp_path / "paper.md").read_text()


@pytest.fixture(scope="module")
def alike_tuned(tmp_path_factory):
    """``tune_alike`` of circle-200hz by random search with a budget of 201, once for the two
    tests below (each works on a copy of its folder): its sets and the folder."""
    import benchmarks.paper as paper

    out = tmp_path_factory.mktemp("alike") / "tuned-once"
    with pytest.MonkeyPatch.context() as m:
        m.setattr(paper, "TASKS", ("circle-200hz",))
        return paper.tune_alike(out, "random", 201), out


@pytest.mark.xdist_group("alike_tuned")
def test_tune_alike_writes_each_result_and_reads_it_back(alike_tuned, tmp_path, monkeypatch):
    import benchmarks.paper as paper

    monkeypatch.setattr(paper, "TASKS", ("circle-200hz",))
    found, tuned_once = alike_tuned
    shutil.copytree(tuned_once, tmp_path, dirs_exist_ok=True)
    schemes = ("ilc", "ilc+ccilc", "ilc+nlccilc", "noilc", "ccnoilc")
    assert set(found) == {("circle-200hz", s) for s in schemes}
    assert found[("circle-200hz", "ccnoilc")].tuning["scheme"] == "ccnoilc"
    files = sorted((tmp_path / "tuned").glob("*.json"))
    assert len(files) == 5 and not list(tmp_path.glob("**/*.tmp"))
    stamps = [f.stat().st_mtime_ns for f in files]
    # an interrupted or repeated run reads them back instead of tuning again
    again = paper.tune_alike(tmp_path, "random", 201)
    assert [f.stat().st_mtime_ns for f in files] == stamps and again == found
    # another budget is tuned again
    paper.tune_alike(tmp_path, "random", 402)
    assert [f.stat().st_mtime_ns for f in files] != stamps


@pytest.mark.xdist_group("alike_tuned")
def test_tune_alike_reuses_a_generated_copy_made_by_the_same_code(alike_tuned, tmp_path,
                                                                  monkeypatch):
    import benchmarks.paper as paper
    import tuning

    monkeypatch.setattr(paper, "TASKS", ("circle-200hz",))
    made, tuned_once = alike_tuned
    shutil.copytree(tuned_once, tmp_path / "docs")
    monkeypatch.setattr(paper, "DOCS_TUNED", tmp_path / "docs" / "tuned")

    class NoTuning:
        default_budget = 201

        def tune(self, *args, **kwargs):
            raise AssertionError("tuned although a set of the same key was there")

    real = tuning.get_tuner
    monkeypatch.setattr(tuning, "get_tuner", lambda name, **kw: NoTuning())
    # a fresh output folder takes the generated copy's sets, and keeps them as its own
    again = paper.tune_alike(tmp_path / "fresh", "random", 201)
    assert again == made and len(list((tmp_path / "fresh" / "tuned").glob("*.json"))) == 5
    # other code, or --retune, tunes afresh
    with pytest.raises(AssertionError, match="tuned although"):
        paper.tune_alike(tmp_path / "fresh", "random", 201, retune=True)
    monkeypatch.setattr(paper, "code_digest", lambda: "0" * 16)
    with pytest.raises(AssertionError, match="tuned although"):
        paper.tune_alike(tmp_path / "other", "random", 201)
    monkeypatch.setattr(tuning, "get_tuner", real)


def test_the_code_digest_covers_every_module_the_tuned_sets_run():
    """A tuned set is reused only for the same code: every project module that the paper's
    tuners and runs import must be one ``benchmarks.paper.code_digest`` reads."""
    import benchmarks.paper as paper

    code = ("import sys, tuning, tuning.cvxpy_tuner, tuning.casadi_tuner, tuning.random_search, "
            "tuning.blackbox, stage_env.runs, stage_env.lifted; "
            "print('\\n'.join(m.__file__ for m in list(sys.modules.values()) "
            "if getattr(m, '__file__', None)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    root = Path(paper.__file__).resolve().parents[1]
    used = {Path(f).resolve().relative_to(root).as_posix() for f in out.stdout.split()
            if Path(f).resolve().is_relative_to(root)}
    read = {f.relative_to(root).as_posix() for f in paper.code_files()}
    assert {u for u in used if u.startswith(("stage_env/", "tuning/"))} <= read
    assert "stage_env/engine.py" in used and "tuning/cvxpy_tuner.py" in used
    # a docstring is not code; a module off the tuners' path is not read
    assert "stage_env/cli.py" not in read and "stage_env/envs/batch.py" not in read


def test_the_code_digest_reads_code_not_docstrings(tmp_path):
    import benchmarks.paper as paper

    a, b, c = tmp_path / "a.py", tmp_path / "b.py", tmp_path / "c.py"
    source = '"""One."""\n\ndef f(x):\n    """Doc."""\n    return x + 1  # note\n'
    a.write_text(source)
    b.write_text('"""Two."""\n\ndef f(x):\n    """Other doc."""\n    return x + 1\n')
    c.write_text('def f(x):\n    return x + 2\n')
    text = [paper._code_text(f) for f in (a, b, c)]
    assert text[0] == text[1] != text[2] and "Doc" not in text[0]
    assert a.read_text() == source  # the file itself is untouched


@pytest.mark.parametrize("state, message", [
    ("[1, 2, 3]", "not a learning state"),
    ('"text"', "not a learning state"),
    ("{not json", "not valid JSON"),
    ("input-outside", "must name a .npy file"),
    ("input-pickle", "cannot read the learned input"),
    ("input-shape", "not a finite learned input"),
])
def test_learn_refuses_a_damaged_state_with_one_line(capsys, tmp_path, state, message):
    """``learn --trial`` on a state folder whose ``state.json`` is a JSON list, a string, not
    JSON, or names a learned input outside the folder, one that needs pickles (never loaded) or
    one of another shape."""
    import numpy as np

    folder = tmp_path / "st"
    assert main(["learn", "circle-200hz", "--state", str(folder), "--init"]) == 0
    capsys.readouterr()
    doc = json.loads((folder / "state.json").read_text())
    if state == "input-outside":
        (folder / "state.json").write_text(json.dumps({**doc, "input": "../u.npy"}))
    elif state == "input-pickle":
        np.save(folder / doc["input"], np.array([{"a": 1}], dtype=object), allow_pickle=True)
    elif state == "input-shape":
        np.save(folder / doc["input"], np.zeros((2, 3)))
    else:
        (folder / "state.json").write_text(state)
    trial = tmp_path / "t.csv"
    trial.write_text("x_um,y_um\n" + "5.0,0.0\n" * 501)  # the task's N + 1 samples
    argv = ["learn", "circle-200hz", "--state", str(folder), "--trial", str(trial)]
    assert message in refused(capsys, argv)


def test_bad_command_line_inputs_are_refused_with_one_line(capsys, tmp_path):
    """An unknown scheme for ``learn``, a gain set that is a JSON array, a sampled path with
    NaN or text, and the dense route asked for on a trial too long for it."""
    assert "unknown scheme 'lqr'" in refused(capsys, ["learn", "circle-200hz", "--scheme", "lqr",
                                                        "--state", str(tmp_path / "s"), "--init"])
    g = tmp_path / "g.json"
    g.write_text("[1, 2, 3]")
    assert "must be a JSON object" in refused(capsys, ["evaluate", "square", "--gains", str(g),
                                                         "--iterations", "1"])
    for body, message in (("1.0,0.0\nnan,1.0\n0.0,1.0\n", "NaN or infinite"),
                          ("1.0,0.0\nabc,1.0\n0.0,1.0\n", "not numeric CSV")):
        (tmp_path / "p.csv").write_text("x_um,y_um\n" + body)
        spec = tmp_path / "p.toml"
        spec.write_text('[trajectory]\nkind = "samples"\nfile = "p.csv"\n')
        assert message in refused(capsys, ["evaluate", str(spec), "--iterations", "1"])
    for toml, message in (('[feedback]\nkp = "one"\n', "feedback.kp must be a number"),
                          ('[truth]\npreset = ["nominal"]\n', "truth.preset must be a string"),
                          ('[trajectory]\ncenter_um = [1, "a"]\n', "trajectory.center_um")):
        spec = tmp_path / "bad.toml"
        spec.write_text(toml)
        assert message in refused(capsys, ["evaluate", str(spec), "--iterations", "1"])
    assert "route 'dense'" in refused(capsys, ["analyze", "circle-5hz", "--scheme", "ilc",
                                                 "--route", "dense"])


def test_a_damaged_leaderboard_record_is_computed_again(tmp_path, capsys):
    """A cell file that is not a record (truncated, or edited into a list) is computed again on
    resume, with a note, and the table is the one of an undamaged run."""
    from benchmarks.leaderboard import cell_name, run_leaderboard

    kw = {"tasks": ["circle-200hz"], "methods": ["pi", "ilc"], "seeds": 1, "iterations": 2,
          "plants": {}}
    doc = run_leaderboard(out_dir=tmp_path / "lb", workers=1, **kw)
    cell = tmp_path / "lb" / "cells" / cell_name("circle-200hz", "ilc", 0)
    for damage in ('{"task": "circle-200', "[1, 2]"):
        cell.write_text(damage)
        again = run_leaderboard(out_dir=tmp_path / "lb", workers=1, **kw)
        assert "not a record" in capsys.readouterr().err
        assert again["rows"] == doc["rows"] and json.loads(cell.read_text())["method"] == "ilc"


def test_scheme_auto_takes_the_recommended_law_and_says_why(capsys, tmp_path):
    """``--scheme auto``: the scheme ``design.recommended_scheme`` names, in the output and in a
    note on stderr; with ``--gains`` refused in one line (a gain file is one law's)."""
    from stage_env.design import recommended_scheme
    from stage_env.tasks import load_task

    assert main(["evaluate", "circle-200hz", "--scheme", "auto", "--iterations", "1", "--seeds",
                 "0", "--json"]) == 0
    out = capsys.readouterr()
    rec = recommended_scheme(load_task("circle-200hz"))
    assert json.loads(out.out)["scheme"] == rec.scheme
    assert out.err.strip() == f"stage-ilc: note: --scheme auto: {rec.scheme} ({rec.reason})"
    gains = tmp_path / "g.json"
    default_params(load_task("circle-200hz"), "ilc").to_json(gains)
    assert "--gains" in refused(capsys, ["evaluate", "circle-200hz", "--scheme", "auto",
                                         "--gains", str(gains)])
    assert "or auto" in refused(capsys, ["evaluate", "circle-200hz", "--scheme", "pid"])
