"""The reachable reference (``benchmarks.reachable``): its search against a brute-force scan, the
reference's rule on records made by hand, the command's output, resumption and refusals."""

import json
import os
from pathlib import Path

import numpy as np
import pytest
from conftest import make_task, refused

from benchmarks import reachable as R
from stage_env.design import default_params
from stage_env.params import params_to_search
from stage_env.simulate import Simulator
from tuning.base import Budget, Objective

#: a short stage (150 samples) with the paper's truth plant and 5 nm gauges
TASK_TOML = ('[trajectory]\nkind = "circle"\nradius_um = 5.0\nfreq_hz = 400.0\nperiods = 3\n'
             '[truth]\npreset = "paper-stage"\n[noise]\nmeasurement_std_um = 0.005\n')


def _small():
    return make_task(freq_hz=400.0, periods=3, noise_std=0.005, truth={"preset": "paper-stage"})


@pytest.mark.parametrize("scheme", ["ilc", "ilc+nlccilc"])
def test_the_search_beats_a_brute_force_scan_of_every_parameter_through_the_defaults(scheme):
    """A search of 100 trials finds a lower score on its own seeds than the best of 21 values of
    each parameter in turn through the defaults' point (the others held there), which the
    defaults themselves do not reach; its best holds on the judge's seeds, and no trial that
    breaks the robust condition was simulated."""
    task = _small()
    doc = R.search(task, scheme, 4, trials=100)
    obj = Objective(Simulator(task), scheme, Budget(10**12), seeds=list(R.SEARCH_SEEDS))
    z0 = params_to_search(default_params(task, scheme), scheme, task.feedback.ki, task.feedback.kp)
    scan = []
    for i in range(z0.size):
        for v in np.linspace(-1.0, 1.0, 21):
            z = z0.copy()
            z[i] = v
            scan.append(R._boxed(obj, z, scheme, task, 4))
    at_defaults = R._boxed(obj, z0, scheme, task, 4)
    assert min(scan) < at_defaults  # the scan finds something: the comparison is not empty
    assert doc["search_score_um"] < min(scan)
    assert doc["simulated"] + doc["rejected"] <= 100 and doc["simulated"] >= 50
    assert doc["judged"]["holds"] and np.isfinite(doc["judged"]["score_um"])
    assert doc["best"]["q_order"] == 4


def _study(scheme, order, score, holds=True):
    return {"scheme": scheme, "q_order": order, "best": {"scheme": scheme, "q": order},
            "judged": {"score_um": score, "holds": holds}}


def test_the_reference_is_the_least_score_among_the_candidates_that_hold():
    """Made by hand: a lower candidate that does not hold is passed over, a refused scheme
    counts for nothing, the defaults win a tie; the multiples are the defaults' score over the
    reference and the floor; no holding candidate: no reference."""
    defaults = {"ilc": {"score_um": 3.0, "holds": True, "params": {"d": "ilc"}},
                "noilc": {"score_um": 0.5, "holds": False, "params": {"d": "noilc"}},
                "ccnoilc": {"refused": "no candidate"}}
    studies = [_study("ilc", 2, 2.0), _study("ilc", 4, 1.0, holds=False), _study("noilc", 4, 2.0)]
    ref = R.reference(defaults, studies)
    assert ref == {"score_um": 2.0, "scheme": "ilc", "source": "search q2",
                   "params": {"scheme": "ilc", "q": 2}}
    assert R.reference({"ilc": {"score_um": 2.0, "holds": True, "params": {}}},
                       [_study("ilc", 2, 2.0)])["source"] == "defaults"
    rec = R.summarise("t", "k", 0.5, defaults, studies, "ilc")
    assert rec["schemes"]["ilc"]["to_reference"] == pytest.approx(1.5)
    assert rec["schemes"]["ilc"]["to_floor"] == pytest.approx(6.0)
    assert rec["schemes"]["ilc"]["searched_um"] == 2.0 and rec["schemes"]["noilc"]["holds"] is False
    assert rec["schemes"]["ccnoilc"] == {"searched_um": None, "refused": "no candidate"}
    assert R.reference({"ilc": defaults["noilc"]}, [_study("ilc", 2, 1.0, holds=False)]) is None
    assert R.summarise("t", "k", 0.0, defaults, studies, None)["schemes"]["ilc"]["to_floor"] is None


def test_the_class_table_counts_the_multiples_of_the_reference_across_tasks():
    """Three tasks made by hand: the defaults at 1x, 1.5x and 4x their references (the last not
    holding), floors that make them 2x, 3x and 8x; the share within 2x and the furthest task."""
    recs = []
    for i, (score, holds) in enumerate([(1.0, True), (1.5, True), (4.0, False)]):
        d = {"ilc": {"score_um": score, "holds": holds, "params": {}}}
        recs.append(R.summarise(f"t{i}", "k", score / [2.0, 3.0, 8.0][i], d,
                                [_study("ilc", 4, 1.0)], "ilc"))
    text = R.class_table(recs, ["ilc"])
    assert "| ilc | 3 | 2 | 1.50 (1.10-3.50) | 3.00 (2.20-7.00) | 2 of 3 |" in text, text
    assert "| recommended | 3 | 2 |" in text
    assert text.index("- t2: ilc 4.00x") < text.index("- t1: ilc 1.50x") < text.index("- t0: ilc 1.00x")


def test_the_command_writes_the_reference_resumes_and_recomputes_a_damaged_study(tmp_path, capsys):
    """``stage-ilc reachable``: the table's row is the record's; the reference is at most the
    defaults' score and the defaults' multiple is their ratio; a rerun computes nothing (no file
    rewritten); a damaged study is computed again to the same numbers."""
    from stage_env.cli import main

    task = tmp_path / "small.toml"
    task.write_text(TASK_TOML)
    out = tmp_path / "out"
    argv = ["reachable", str(task), "--schemes", "ilc", "--orders", "2,4", "--trials", "12",
            "--workers", "1", "--out", str(out)]
    assert main(argv) == 0
    table = capsys.readouterr().out
    (folder,) = [p for p in out.iterdir() if p.name.startswith("small__")]
    rec = json.loads((folder / "reachable.json").read_text())
    d = rec["schemes"]["ilc"]
    assert rec["reference"]["score_um"] <= d["score_um"]
    assert d["to_reference"] == pytest.approx(d["score_um"] / rec["reference"]["score_um"])
    assert d["to_floor"] == pytest.approx(d["score_um"] / rec["floor_um"])
    assert f"| small | {rec['floor_um'] * 1e3:.3f} | {rec['reference']['score_um'] * 1e3:.3f} |" in table
    files = sorted(folder.glob("*.json"))
    assert [f.name for f in files] == ["ilc__defaults.json", "ilc__q2.json", "ilc__q4.json",
                                       "reachable.json", "recommended.json"]
    before = {f.name: f.stat().st_mtime_ns for f in files if f.name != "reachable.json"}
    first = json.loads((folder / "ilc__q4.json").read_text())
    assert main(argv) == 0
    assert {f: (folder / f).stat().st_mtime_ns for f in before} == before
    (folder / "ilc__q4.json").write_text('{"trials": 12, "plant"')  # cut by a kill
    os.utime(folder / "ilc__q2.json")
    assert main(argv) == 0
    again = json.loads((folder / "ilc__q4.json").read_text())
    first.pop("seconds"), again.pop("seconds")
    assert again == first


@pytest.mark.parametrize("argv, says", [
    (["reachable"], "give a task"),
    (["reachable", "square", "--schemes", "pi"], "'pi' is not a learning scheme"),
    (["reachable", "square", "--orders", "2,x"], "--orders"),
    (["reachable", "no-such-task"], "unknown task 'no-such-task'"),
    (["reachable", "square", "--trials", "0"], "--trials"),
    (["reachable", "square", "--schemes", "ilc", "--search", "noilc"], "noilc is not among --schemes"),
])
def test_bad_input_is_refused_in_one_line(capsys, argv, says):
    assert says in refused(capsys, argv)


def test_the_drawn_stages_are_the_sweeps_draw_and_a_refusal_is_listed(tmp_path, monkeypatch):
    """``--drawn``: the sweep's first stages in its order, labelled by the sweep's ids, each
    built (a sampled path from its written points, also where ``--out`` is a relative folder)
    or listed with the loader's reason."""
    from benchmarks.sweep import draw_specs, spec_id

    monkeypatch.chdir(tmp_path)
    stages, refusals = R.drawn_stages(6, Path("out"))
    assert not [r for r in refusals if "does not exist" in r]  # the 4th is a sampled path
    elsewhere = dict(R.drawn_stages(6, tmp_path / "elsewhere")[0])
    assert {label: R.stage_key(t) for label, t in stages} == {
        label: R.stage_key(t) for label, t in elsewhere.items()}  # records found from any folder
    ids = [f"drawn-{spec_id(s, r)}" for s, r in draw_specs(6)]
    assert len(stages) + len(refusals) == 6
    assert [label for label, _ in stages] == [i for i in ids if not any(x.startswith(i) for x in refusals)]
    for label, task in stages:
        assert task.name == label and Simulator(task).n >= 28


def test_a_missing_optional_dependency_is_refused_in_one_line(capsys, monkeypatch):
    """Without optuna (the searches' sampler) or Hypothesis (the sweep's draw of ``--drawn``),
    one line naming the extra to install, not a traceback from a worker."""
    import sys

    monkeypatch.setitem(sys.modules, "optuna", None)
    assert "needs optuna: pip install -e '.[tune]'" in refused(capsys, ["reachable", "square"])
    monkeypatch.undo()
    monkeypatch.delitem(sys.modules, "benchmarks.sweep", raising=False)
    monkeypatch.setitem(sys.modules, "hypothesis", None)
    assert "--drawn needs the class sweep's draw" in refused(
        capsys, ["reachable", "--drawn", "1", "--out", "/nonexistent-never-written"])
