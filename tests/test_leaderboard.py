"""The leaderboard: ranking rule, resume, failing cells, the Dask executor, workers that end
with their parent."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from benchmarks.leaderboard import cell_name, rank, run_leaderboard

TINY = {"tasks": ["circle-200hz"], "methods": ["pi", "ilc", "random"], "seeds": 2,
        "iterations": 3, "budgets": {"random": 20},  # too small: the random cells fail
        "plants": {"gain+15%": {"preset": "nominal", "gain_scale_x": 1.15}}}


def _row(task, method, score, worst, divergences=0, holds=True, failed=0):
    return {"task": task, "method": method, "failed": failed, "divergences": divergences,
            "holds": holds, "score_um": score, "worst_plant_score_um": worst}


def test_ranking_follows_the_stated_rule():
    rows = [  # two tasks; b diverges on task 1, c failed on task 2, d does not hold on task 2
        _row("t1", "a", 2.0, 3.0), _row("t1", "b", 1.0, 9.0, divergences=1),
        _row("t1", "c", 3.0, 4.0), _row("t1", "d", 2.5, 2.5),
        _row("t2", "a", 2.0, 3.0), _row("t2", "b", 1.0, 2.0),
        {"task": "t2", "method": "c", "failed": 1, "cells": 1},
        _row("t2", "d", 0.5, 0.5, holds=False),
    ]
    r = rank(rows, ["t1", "t2"], ["a", "b", "c", "d"])
    # t1: a (1), d (2), c (3), b (4, diverged); t2: b (1), a (2), then d (held not) and c
    # (failed) after every method that holds, by score: d (3), c (4)
    assert [x["method"] for x in r] == ["a", "d", "b", "c"]
    assert [x["mean_rank"] for x in r] == [1.5, 2.5, 2.5, 3.5]
    # the tie of d and b in mean rank is broken by the worst score over the plants: d's is lower
    assert r[1]["mean_worst_plant_score_um"] < r[2]["mean_worst_plant_score_um"]


def test_the_normalised_score_on_hand_made_numbers():
    from benchmarks.reachable import normalised

    assert normalised(10.0, 1.0, 100.0) == pytest.approx(0.5)  # one decade of two left
    assert normalised(1.0, 1.0, 100.0) == 0.0 and normalised(100.0, 1.0, 100.0) == 1.0
    assert normalised(0.1, 1.0, 100.0) == pytest.approx(-0.5)  # better than the reference
    assert normalised(1000.0, 1.0, 100.0) == pytest.approx(1.5)  # worse than the feedback alone
    for bad in ((2.0, 5.0, 5.0), (2.0, 6.0, 5.0), (float("nan"), 1.0, 5.0), (2.0, 1.0, np.inf),
                (0.0, 1.0, 5.0), (2.0, -1.0, 5.0)):
        with pytest.raises(ValueError, match="normalised"):
            normalised(*bad)


def test_the_board_ranks_by_the_mean_normalised_score_where_every_task_has_a_reference():
    """Two stages of scales 1000x apart, each score placed between its stage's reference and PI
    trial; a method that does not hold counts as 1 or the stage's worst, whichever is larger."""
    from benchmarks.leaderboard import _place

    rows = [_row("t1", "pi", 10.0, 10.0), _row("t1", "a", 1.1, 1.1), _row("t1", "b", 1.0, 1.0),
            _row("t1", "c", 0.9, 0.9, holds=False),
            _row("t2", "pi", 0.02, 0.02), _row("t2", "a", 0.010, 0.01),
            _row("t2", "b", 0.018, 0.02), _row("t2", "c", 0.011, 0.011)]
    _place(rows, ["t1", "t2"], {"t1": 1.0, "t2": 0.01})
    got = {(r["task"], r["method"]): r["normalised"] for r in rows}
    def z(score, ref, pi):
        return np.log(score / ref) / np.log(pi / ref)

    assert got[("t1", "a")] == pytest.approx(z(1.1, 1.0, 10.0))
    assert got[("t2", "b")] == pytest.approx(z(0.018, 0.01, 0.02))
    r = rank(rows, ["t1", "t2"], ["pi", "a", "b", "c"])
    assert [x["method"] for x in r] == ["a", "b", "c", "pi"]
    assert r[0]["mean_normalised"] == pytest.approx((z(1.1, 1.0, 10.0) + 0.0) / 2)
    # c does not hold on t1: it counts there as 1 (the PI trial), not as its 0.9 um
    assert r[2]["mean_normalised"] == pytest.approx((1.0 + z(0.011, 0.01, 0.02)) / 2)
    # without a reference on one task the board falls back to the mean rank
    _place(rows, ["t1", "t2"], {"t1": 1.0})
    assert rank(rows, ["t1", "t2"], ["pi", "a", "b", "c"])[0]["mean_normalised"] is None


def test_the_named_stages_references_are_found_and_a_changed_task_finds_none():
    import json as _json

    from benchmarks.reachable import REFERENCES, reference_um, stage_key
    from stage_env.tasks import load_task

    task = load_task("circle-200hz")
    rec = _json.loads(next(REFERENCES.glob(f"*__{stage_key(task)}/reachable.json")).read_text())
    assert reference_um(task) == rec["reference"]["score_um"] > 0
    assert reference_um(task.with_overrides(noise={"measurement_std_um": 0.004})) is None


def test_resume_skips_finished_cells_and_gives_the_same_table(tmp_path):
    out = tmp_path / "lb"
    doc1 = run_leaderboard(out_dir=out, workers=1, **TINY)
    cells = out / "cells"
    assert len(list(cells.glob("*.json"))) == 6 and not list(out.rglob("*.tmp"))
    failed = json.loads((cells / cell_name("circle-200hz", "random", 0)).read_text())
    assert "too small" in failed["error"]  # recorded, and the run went on
    assert [r["failed"] for r in doc1["rows"]] == [0, 0, 2]
    # an interrupted run: one finished cell is missing; the others must not be recomputed
    (cells / cell_name("circle-200hz", "ilc", 1)).unlink()
    kept = cells / cell_name("circle-200hz", "pi", 0)
    mtime = kept.stat().st_mtime_ns
    doc2 = run_leaderboard(out_dir=out, workers=1, **TINY)
    assert kept.stat().st_mtime_ns == mtime
    assert doc2["rows"] == doc1["rows"] and doc2["ranking"] == doc1["ranking"]
    assert (out / "leaderboard.md").read_text().count("| circle-200hz |") == 3
    ilc = next(x for x in doc2["rows"] if x["method"] == "ilc")
    for k in ("score_um", "score_at_iteration_um", "score_at_horizon_um", "holds",
              "contour_rms_at_iteration_um", "tracking_rms_at_horizon_um", "ratio_to_floor"):
        assert k in ilc, k


@pytest.mark.parametrize("executor, workers", [("dask", 1), ("local", 2)])
def test_worker_executors_give_the_same_cells_as_in_process(tmp_path, executor, workers):
    """Dask, and the local pool of spawned processes (one Numba thread each), against the
    cells computed in this process; a tuner's cells are queued once its tuning job is back."""
    if executor == "dask":
        pytest.importorskip("distributed")
    kw = {**TINY, "seeds": 1}
    a = run_leaderboard(out_dir=tmp_path / "local", workers=1, **kw)
    b = run_leaderboard(out_dir=tmp_path / "dask", executor=executor, workers=workers, **kw)
    for name in (cell_name("circle-200hz", "pi", 0), cell_name("circle-200hz", "ilc", 0)):
        ca = json.loads((tmp_path / "local" / "cells" / name).read_text())
        cb = json.loads((tmp_path / "dask" / "cells" / name).read_text())
        ca.pop("wall_time_s")
        cb.pop("wall_time_s")
        # eigenvalue numbers agree to rounding (LAPACK's thread count differs between the
        # driver and the workers, and rho is ill-conditioned); everything simulated is equal
        for k in ("rho", "norm2"):
            assert ca.pop(k) == pytest.approx(cb.pop(k), rel=1e-8)
        assert ca == cb
    assert (tmp_path / "dask" / "cells" / cell_name("circle-200hz", "random", 0)).exists()
    for ra, rb in zip(a["rows"], b["rows"], strict=True):
        assert {k: v for k, v in ra.items() if k not in ("rho", "norm2", "tuning_time_s")} == \
            {k: v for k, v in rb.items() if k not in ("rho", "norm2", "tuning_time_s")}


def test_bad_leaderboard_input(tmp_path):
    with pytest.raises(ValueError, match="nope"):
        run_leaderboard(["circle-200hz"], ["nope"], 1, tmp_path)
    with pytest.raises(ValueError, match="seeds"):
        run_leaderboard(["circle-200hz"], ["pi"], 0, tmp_path)
    with pytest.raises(ValueError, match="executor"):
        run_leaderboard(["circle-200hz"], ["pi"], 1, tmp_path, executor="spark")
    with pytest.raises(ValueError, match="nowhere"):
        run_leaderboard(["nowhere"], ["pi"], 1, tmp_path)


# --- a killed run resumes to the same table -------------------------------------------------------
KILLABLE = {"tasks": ["circle-200hz"], "methods": ["pi", "random", "rl"], "seeds": 2,
            "iterations": 3, "budgets": {"random": 4 * 201, "rl": 2048},  # rl: two rollouts of 1024
            "plants": {"gain+15%": {"preset": "nominal", "gain_scale_x": 1.15}},
            "tuner_options": {"rl": {"checkpoint_every": 1024, "eval_every": 1024}}}
TIMING = {"wall_time_s", "tuning_time_s", "train_wall_time_s"}


class _Killed(BaseException):
    """A kill: not an ``Exception``, so neither a tuning job nor a cell records it and goes on."""


def _untimed(doc):
    if isinstance(doc, dict):
        return {k: _untimed(v) for k, v in doc.items() if k not in TIMING}
    if isinstance(doc, list):
        return [_untimed(v) for v in doc]
    return doc


def _kill_on_call(monkeypatch, owner, name: str, at: int, before=None) -> None:
    """Replace ``owner.name`` by a function that, on its ``at``-th call, runs ``before(*args)``
    (if given) and is killed; the other calls go through."""
    real = getattr(owner, name)
    count = [0]

    def wrapped(*args, **kwargs):
        count[0] += 1
        if count[0] == at:
            if before is not None:
                before(*args)
            raise _Killed
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapped)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("lb") / "through"
    return out, run_leaderboard(out_dir=out, workers=1, **KILLABLE)


def _arm(point: str, m) -> None:
    import benchmarks.leaderboard as lb
    import tuning.base
    from tuning.rl.vec_env import StageVecEnv

    if point == "tuning":  # the random search's third candidate
        _kill_on_call(m, tuning.base.Objective, "__call__", 3)
    elif point == "rl-training":  # mid-way through the second rollout, after the checkpoint
        _kill_on_call(m, StageVecEnv, "step_wait", 1024 // 16 + 10)
    elif point == "between-cells":  # two cells written, the third not started
        _kill_on_call(m, lb, "run_cell", 3)
    else:  # "cell-write": the second cell's file half written, as a kill leaves it
        def half_written(path, data):
            path = Path(path)
            path.with_name(f".{path.name}.tmp99999").write_text(str(data)[: len(str(data)) // 2])

        real = lb.atomic_write
        cells = [0]

        def write(path, data):
            if Path(path).parent.name == "cells":
                cells[0] += 1
                if cells[0] == 2:
                    half_written(path, data)
                    raise _Killed
            return real(path, data)

        m.setattr(lb, "atomic_write", write)


@pytest.mark.xdist_group("leaderboard_uninterrupted")  # one worker computes the fixture
@pytest.mark.parametrize("point", ["tuning", "rl-training", "between-cells", "cell-write"])
def test_a_killed_leaderboard_resumes_to_the_uninterrupted_table(uninterrupted, tmp_path,
                                                                  monkeypatch, point):
    """Killed during a tuning job, during the RL training, between two cells and while a cell
    is written, then run again with the same arguments: every field of the table and of every
    cell equals the uninterrupted run's, the timing fields aside (the RL training resumes from
    its checkpoint to the same policy, and counts the whole training's trials)."""
    through, doc = uninterrupted
    out = tmp_path / "killed"
    with monkeypatch.context() as m:
        _arm(point, m)
        with pytest.raises(_Killed):
            run_leaderboard(out_dir=out, workers=1, **KILLABLE)
    if point == "rl-training":
        assert json.loads((out / "tuned" / "circle-200hz__rl_policy" / "checkpoints"
                           / "latest.json").read_text())["timesteps"] == 1024
    resumed = run_leaderboard(out_dir=out, workers=1, **KILLABLE)
    assert _untimed(resumed) == _untimed(doc)
    for cell in sorted((through / "cells").glob("*.json")):
        a = json.loads(cell.read_text())
        b = json.loads((out / "cells" / cell.name).read_text())
        assert _untimed(b) == _untimed(a), cell.name
    rl = json.loads((out / "tuned" / cell_name("circle-200hz", "rl", "tuned")).read_text())
    assert rl["gains"]["tuning"]["trials_used"] == json.loads(
        (through / "tuned" / cell_name("circle-200hz", "rl", "tuned")).read_text()
    )["gains"]["tuning"]["trials_used"]


def _running(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, ended and not yet reaped, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_a_killed_leaderboard_parent_leaves_no_worker_running(tmp_path):
    """The local executor's workers, busy with long jobs, end within seconds of their parent
    being killed outright (SIGKILL: no clean-up of its own runs)."""
    script = tmp_path / "parent.py"
    script.write_text(
        "import time\n"
        "from benchmarks.leaderboard import _Executor\n"
        "if __name__ == '__main__':  # the spawned workers import this file\n"
        "    with _Executor('local', None, 2, 2) as ex:\n"
        "        ex.add('a', time.sleep, (300,))\n"
        "        ex.add('b', time.sleep, (300,))\n"
        "        time.sleep(1.0)\n"
        "        print(' '.join(str(p) for p in ex.pool._processes), flush=True)\n"
        "        for _ in ex.results():\n"
        "            pass\n")
    root = Path(__file__).resolve().parents[1]
    parent = subprocess.Popen([sys.executable, str(script)], cwd=root, stdout=subprocess.PIPE,
                              text=True, env={**os.environ, "PYTHONPATH": str(root)})
    try:
        pids = [int(p) for p in parent.stdout.readline().split()]
        assert len(pids) == 2 and all(_running(p) for p in pids)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=30)
        deadline = time.monotonic() + 20.0
        while any(_running(p) for p in pids) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_running(p) for p in pids), "workers outlived their killed parent"
    finally:
        if parent.poll() is None:
            parent.kill()


def test_a_pool_sets_its_workers_threads_and_leaves_this_processs_environment_as_it_was():
    """Each worker of ``process_pool(2)`` runs Numba kernels on ``cpu_count // 2`` threads,
    and this process's thread variables are what they were after the pool (Numba rereads
    ``NUMBA_NUM_THREADS`` at every compile and refuses a new value once its threads run)."""
    import numba

    from benchmarks.pool import BLAS_VARIABLES, process_pool

    names = ("NUMBA_NUM_THREADS", *BLAS_VARIABLES)
    before = {v: os.environ.get(v) for v in names}
    with process_pool(2) as pool:
        threads = pool.submit(numba.get_num_threads).result()
        worker_env = pool.submit(os.getenv, "OPENBLAS_NUM_THREADS").result()
    share = str(max(1, (os.cpu_count() or 1) // 2))
    assert threads == int(before["NUMBA_NUM_THREADS"] or share)
    assert worker_env == (before["OPENBLAS_NUM_THREADS"] or share)
    assert {v: os.environ.get(v) for v in names} == before


def test_the_boards_drawn_stages_are_fixed_distinct_and_have_their_references(tmp_path):
    """The drawn stages' task files are the same bytes on every call, load back as the spec
    they were written from (a float stays a float, an int an int), have distinct labels and
    each its reachable reference; more stages than qualify is one line."""
    from benchmarks.reachable import BOARD_DRAW, board_stages, reference_um, spec_toml
    from benchmarks.sweep import draw_specs
    from stage_env.tasks import load_task

    a = board_stages(4, tmp_path / "a")
    b = board_stages(4, tmp_path / "b")
    assert [p.name for p in a] == [p.name for p in b] and len({p.name for p in a}) == 4
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
    for p in a:
        assert reference_um(load_task(str(p))) is not None
    spec, rows = next((s, r) for s, r in draw_specs(BOARD_DRAW) if r is None)
    f = tmp_path / "t.toml"
    f.write_text(spec_toml(spec))
    assert load_task(str(f)).spec == spec
    with pytest.raises(ValueError, match="only"):
        board_stages(BOARD_DRAW + 1, tmp_path / "c")
