"""The class sweep's fast profile: a fixed draw of tasks from ``benchmarks.sweep.task_specs``
(mixed model orders and forms, sample rates, perturbed truth plants, circles, squares,
Lissajous figures that may stop, sampled paths with dwells), each run through the commands by
``benchmarks.sweep.check_task``. The long profile (``make sweep``, 300 tasks, every scheme) is
reported in benchmarks/README.md."""

import importlib
import json

import pytest

from benchmarks.sweep import FAST_SCHEMES, check_task, design_times, draw_specs, spec_id, table

#: drawn tasks of the fast profile, the long profile's first (2-16 s each: two schemes, 60
#: iterations; 111 s in all on one core)
FAST_TASKS = 16


@pytest.mark.parametrize("drawn", draw_specs(FAST_TASKS), ids=lambda d: spec_id(*d))
def test_drawn_tasks_run_through_every_command(drawn):
    """Each of the long profile's first ``FAST_TASKS`` drawn tasks builds or is refused with one
    line; on those that build, the designed defaults of ``ilc`` and ``ilc+nlccilc`` run 60
    iterations on the drawn truth plant with finite metrics, ``analyze`` gives finite radii, the
    environment and its vector env step with finite observations and rewards, one ``learn`` step
    gives a finite input, and no LAPACK or ARPACK message reaches the console; and the
    defaults hold over those 60 iterations (judged at 30 and 60: the long profile judges 200,
    benchmarks/README.md)."""
    spec, rows = drawn
    rec = check_task(spec, rows, schemes=FAST_SCHEMES, iterations=60)
    assert not rec["failures"], (rec["summary"], rec["failures"])
    if rec["refused"] is not None:
        assert "\n" not in rec["refused"] and rec["refused"]
    else:
        assert rec["holds"] == dict.fromkeys(FAST_SCHEMES, True), (rec["summary"], rec["holds"])


def test_the_draw_is_fixed_and_the_report_counts_what_it_holds(tmp_path, monkeypatch):
    """The long profile's draw is the same on every call (an interrupted sweep resumes on the
    same tasks), covers every path kind and model form, and its report counts refusals by
    reason, failures with their task, and the defaults that hold."""
    a, b = draw_specs(40), draw_specs(40)
    assert [spec_id(*d) for d in a] == [spec_id(*d) for d in b]
    # nor does it move when a module of the project with other literals is imported (Hypothesis
    # draws constants from the imported code: the sweep's draw must not)
    (tmp_path / "sweep_literals.py").write_text(
        "A = 0.7531\nB = 4249.5\nC = (17, 601, 29999, 3.0e-6)\nD = 'lissajous'\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.import_module("sweep_literals")
    assert [spec_id(*d) for d in draw_specs(40)] == [spec_id(*d) for d in a]
    kinds = {s["trajectory"]["kind"] for s, _ in a}
    assert kinds == {"circle", "square", "lissajous", "samples"}
    forms = {next(iter(t)) for s, _ in a for t in s["nominal"].values()}
    assert forms == {"theta0", "num", "A"}
    assert any(len(s["nominal"]["x"].get("den", [0] * 3)) != len(s["nominal"]["y"].get("den", [0] * 3))
               for s, _ in a)  # axes of different orders
    json.dumps(a)  # a spec is plain data
    recs = [{"id": "a", "summary": "s", "refused": "too short", "failures": [], "holds": {}, "beats_pi": {},
             "worst_to_pi": {}},
            {"id": "b", "summary": "t", "refused": None, "failures": ["ValueError: x (f.py:1)"],
             "holds": {"ilc": True}, "beats_pi": {"ilc": False}, "worst_to_pi": {"ilc": 1.5},
             "score_to_pi": {"ilc": 1.2}, "score_to_floor": {"ilc": None}, "pi_tracking_ratio": 0.1,
             "periods": 3},
            {"id": "c", "summary": "u", "refused": None, "failures": [], "holds": {"ilc": False},
             "beats_pi": {"ilc": False}, "worst_to_pi": {"ilc": 3.0}, "score_to_pi": {"ilc": 2.2},
             "score_to_floor": {"ilc": 40.0}, "pi_tracking_ratio": 1.2, "periods": 1}]
    text = table(recs)
    assert "- refused: 1" in text and "1 x too short" in text and "- failed: 1" in text
    assert "`b` t: ValueError: x (f.py:1)" in text
    # ran 2, hold 1; below PI 0 of 2; where the PI loop follows the path (b only) 0 of 1
    # the ranked score over the PI trial's: median of 1.2 and 2.2, and its 10 and 90 % points;
    # over the floor: the one noisy task's (a noise-free task has no ratio)
    assert ("| ilc | 2 | 1 of 2 (50.0 %) | 0 of 2 (0.0 %) | 0 of 1 (0.0 %) | 1.70 (1.30-2.10) | "
            "40.00 (40.00-40.00) |") in text, text
    assert "- `c` u: ilc" in text and "- `b` t (PI tracking 0.10x the path's RMS): ilc 1.50x" in text


def test_the_report_gives_each_rules_design_time():
    """``design_times``: the PD schemes' seconds summed per task (they share one design, which
    the first pays), each norm-optimal scheme's apart; the median and the largest with its task."""
    recs = [{"id": "p", "design_s": {"ilc": 3.0, "ilc+nlccilc": 0.0, "noilc": 1.0}},
            {"id": "q", "design_s": {"ilc": 5.0, "noilc": 2.5}}, {"id": "old"}]
    lines = design_times(recs)
    assert lines[0].endswith("median 4.0 s, largest 5.0 s (`q`), over 2 tasks"), lines
    assert lines[1] == "- design time of the noilc rule: median 1.8 s, largest 2.5 s (`q`), over 2 tasks"
    assert len(lines) == 2  # no ccnoilc times: no line
