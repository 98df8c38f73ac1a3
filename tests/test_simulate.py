import numpy as np
import pytest
from conftest import make_task

from stage_env.design import default_params
from stage_env.gains import GainSet
from stage_env.records import TrialIO
from stage_env.runs import learning_run
from stage_env.simulate import LearningRun, Simulator, noise_floor
from stage_env.tasks import load_task


def _run_trial_kernels(sim, kernels, uff, noise, dist):
    """``(position, voltage, saturated)`` of the trials of ``uff`` by each compiled kernel."""
    runs = uff.shape[0]
    outs = []
    for kernel in kernels:
        y, u, sat = np.empty((runs, 2, sim.n + 1)), np.empty((runs, 2, sim.n)), np.zeros(runs, bool)
        kernel(sim.plant, sim.reference, TrialIO(uff, noise, dist, y, u, sat))
        outs.append((y, u, sat))
    return outs


def test_fast_kernel_equals_reference_on_paper_stage(rng):
    task = load_task("circle-200hz").with_overrides(
        truth={"voltage_limit_v": 30.0}, noise={"disturbance_std_v": 0.01}
    )
    fast, ref = Simulator(task, fast=True), Simulator(task, fast=False)
    uff = 5 * rng.standard_normal((3, 2, fast.n))
    noise, dist = fast.draw_noise(fast.rngs([0, 1, 2]))
    a, b = fast.trial(uff, noise, dist), ref.trial(uff, noise, dist)
    np.testing.assert_allclose(a.position, b.position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.voltage, b.voltage, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(a.saturated, b.saturated)
    assert a.saturated.any()
    assert np.abs(a.voltage).max() <= 30.0


def test_four_state_kernel_equals_the_general_kernel_bit_for_bit(rng):
    """The compiled trial path for 4 states per axis (8-trial vector blocks, a last block of
    one trial padded) against the general per-state loop: the same numbers exactly, with
    saturation, hysteresis and disturbance; and the threaded batch path against one call."""
    from stage_env.trial import _trial_kernel, trial_general_kernel

    task = load_task("circle-200hz").with_overrides(
        truth={"voltage_limit_v": 45.0}, noise={"disturbance_std_v": 0.01}
    )
    sim = Simulator(task)
    assert sim.plant.A.shape[1] == 4
    runs = 9
    uff = rng.standard_normal((runs, 2, sim.n)) * np.linspace(0.0, 10.0, runs)[:, None, None]
    noise, dist = sim.draw_noise(sim.rngs(range(runs)))
    outs = _run_trial_kernels(sim, (_trial_kernel, trial_general_kernel), uff, noise, dist)
    for a, b in zip(*outs, strict=True):
        np.testing.assert_array_equal(a, b)
    assert outs[0][2].any() and not outs[0][2].all()
    batch = sim.trial(uff, noise, dist)  # 9 runs: the threaded path
    np.testing.assert_array_equal(batch.position, outs[0][0])
    np.testing.assert_array_equal(batch.voltage, outs[0][1])


@pytest.mark.parametrize("scheme", ["ilc", "ilc+ccilc", "ilc+nlccilc"])
def test_compiled_learning_update_equals_numpy_bit_for_bit(rng, scheme):
    """``learning_update``'s one compiled call against its NumPy operations: batches, one run
    without a run axis, a broadcast direction (the linear contour estimate), delta = 0."""
    from stage_env.schemes import learning_update

    sim = Simulator("circle-200hz")
    n = sim.n
    u, e = rng.standard_normal((4, 2, n)), rng.standard_normal((4, 2, n + 1))
    eps = 0.02 * rng.standard_normal((4, n + 1))
    g = default_params(sim.task, "ilc+nlccilc")
    for gains, direction in ((g, rng.standard_normal((4, 2, n + 1))),
                             (g.replace(delta_um=0.0), sim.normal),
                             (g.replace(ki=(900.0, 0.0)), sim.normal),
                             (g.replace(ki=(300.0, 1500.0)), rng.standard_normal((4, 2, n + 1)))):
        fast = learning_update(scheme, gains, u, e, eps, direction)
        ref = learning_update(scheme, gains, u, e, eps, direction, fast=False)
        np.testing.assert_array_equal(fast, ref)
        one = learning_update(scheme, gains, u[1], e[1], eps[1], np.broadcast_to(direction, e.shape)[1])
        np.testing.assert_array_equal(one, ref[1])
    assert np.abs(fast - u).max() > 1e-3  # the update did something


def test_vector_lane_nonlinear_gain_equals_the_scalar_loop_bit_for_bit(rng, monkeypatch):
    """``ilc+nlccilc``'s update row with its nonlinear gain 8 samples at a time
    (``schemes._cc_lanes``) against the scalar loop alone (the row run in Python without the
    lanes): the same bits, signs of zero included, through NaN, +-inf, zero and |eps| = delta,
    on lengths with and without a tail of n % 8 samples and shorter than 8."""
    from stage_env import schemes

    g = np.array([0.3, 0.4, 0.05, 0.06, 800.0, 0.7, 0.08, 2.5, 0.01])
    for n in (500, 203, 7):
        u, e = rng.standard_normal((2, n)), rng.standard_normal((2, n + 1))
        eps = 0.02 * rng.standard_normal(n + 1)
        direction = rng.standard_normal((2, n + 1))
        eps[:6] = (np.nan, np.inf, -np.inf, 0.0, -0.0, 0.01)
        direction[1, 3] = np.nan
        outs = [np.empty((2, n)), np.empty((2, n))]
        schemes.update_row(2, g, u, e, eps, direction, schemes.TS_S, outs[0])
        monkeypatch.setattr(schemes, "_cc_lanes", None)
        schemes._update_row(2, g, u, e, eps, direction, schemes.TS_S, outs[1])  # the scalar loop
        monkeypatch.undo()
        np.testing.assert_array_equal(outs[0], outs[1])  # NaN where NaN, the bits elsewhere
        np.testing.assert_array_equal(np.signbit(outs[0]), np.signbit(outs[1]))
    assert np.isnan(outs[0]).any() and np.isfinite(outs[0]).any()


def test_linear_truth_matches_closed_loop_filters():
    from scipy import signal

    from stage_env.feedback import closed_loop

    sim = Simulator(make_task("circle", truth={"preset": "nominal", "gain_scale_x": 1.1,
                                                "flexible_mode_hz": 2000.0}))
    u = np.zeros((1, 2, sim.n))
    u[0, 0, 3] = 1.0
    resp = sim.trial(u).position[0, 0] - sim.trial(0 * u).position[0, 0]
    b, a = closed_loop(sim.truth_axes[0], sim.task.feedback)["process"]
    imp = np.zeros(sim.n + 1)
    imp[3] = 1.0
    np.testing.assert_allclose(resp, signal.lfilter(b, a, imp), atol=1e-10)


def test_determinism_and_common_random_numbers():
    h1 = learning_run("circle-200hz", "ilc", iterations=3, seeds=[4, 5])
    h2 = learning_run("circle-200hz", "ilc", iterations=3, seeds=[4, 5])
    for k in h1.metrics:
        np.testing.assert_array_equal(h1.metrics[k], h2.metrics[k])
    # The same seed gives the same noise at each iteration whatever the scheme and gains.
    sim = Simulator("circle-200hz")
    ra = LearningRun(sim, "ilc", [7])
    rb = LearningRun(sim, "ilc+nlccilc", [7])
    for _ in range(3):
        ra.step(GainSet())
        rb.step(GainSet(kp=(1.0, 1.0)))
        np.testing.assert_allclose(ra.record.measured - ra.record.position,
                                   rb.record.measured - rb.record.position, rtol=0, atol=1e-14)
    assert not np.allclose(ra.record.position, rb.record.position)


def test_history_shapes_and_flags():
    h = learning_run("circle-200hz", "ilc+nlccilc", iterations=4, seeds=[0, 1, 2])
    assert h.metrics["contour_rms_um"].shape == (5, 3)
    assert h.metrics["tracking_rms_um"].shape == (5, 3, 2)
    for k in ("contour_max_um", "contour_rms_measured_um", "input_rms_v", "input_peak_v",
              "saturated", "diverged"):
        assert k in h.metrics
    assert h.last.position.shape == (3, 2, 501)
    assert not h.diverged.any()


def test_every_learning_scheme_beats_pi_tenfold_at_200hz():
    seeds = [0, 1, 2]
    pi = learning_run("circle-200hz", "pi", iterations=30, seeds=seeds).final()["contour_rms_um"]
    for scheme in ("ilc", "ilc+ccilc", "ilc+nlccilc"):
        f = learning_run("circle-200hz", scheme, iterations=30, seeds=seeds).final()
        assert 10 * f["contour_rms_um"].mean() <= pi.mean(), scheme


def test_divergence_is_flagged_and_finite():
    g = GainSet(kp=(200.0, 200.0), kd=(0.0, 0.0), q_cutoff_hz=9000.0)
    h = learning_run("circle-200hz", "ilc", g, iterations=15, seeds=[0])
    assert h.diverged.all()
    for v in h.metrics.values():
        assert np.all(np.isfinite(v))


def test_noise_floor_matches_monte_carlo():
    """Deviation caused by gauge noise alone, along the path normal, has the floor's RMS."""
    task = make_task("circle", noise_std=0.005)
    sim = Simulator(task)
    floor = noise_floor(sim)
    clean = sim.trial(np.zeros((1, 2, sim.n))).position
    seeds = list(range(1000))
    noise, _ = sim.draw_noise(sim.rngs(seeds))
    rec = sim.trial(np.zeros((len(seeds), 2, sim.n)), noise)
    dev = np.einsum("rin,in->rn", (rec.position - clean)[..., sim.measure],
                    sim.normal[:, sim.measure])
    assert np.sqrt(np.mean(dev**2)) == pytest.approx(floor, rel=0.03)


def test_learning_never_beats_the_noise_floor():
    task = load_task("circle-200hz").with_overrides(noise={"measurement_std_um": 0.05})
    h = learning_run(task, "ilc", iterations=30, seeds=[0, 1, 2, 3])
    assert h.metrics["contour_rms_um"].mean(axis=1).min() >= 0.9 * h.noise_floor_um


def test_bad_feedforward_shape():
    sim = Simulator("circle-200hz")
    with pytest.raises(ValueError, match="shape"):
        sim.trial(np.zeros((1, 2, 10)))


@pytest.mark.parametrize("hysteresis", [True, False])
def test_vector_lane_trial_kernel_equals_the_scalar_kernel_bit_for_bit(rng, hysteresis):
    """``_trial_lanes_loop`` (8 trials as two 8-lane vectors) against the scalar general kernel:
    the same bits in positions, voltages and saturation flags, with and without hysteresis,
    and where a feedforward holds NaN and inf (a diverged run's signals)."""
    from stage_env.trial import LANE_TRIALS, trial_general_kernel, trial_lanes_kernel
    task = load_task("circle-200hz").with_overrides(
        truth={"voltage_limit_v": 40.0, "hysteresis": hysteresis},
        noise={"disturbance_std_v": 0.01},
    )
    sim = Simulator(task)
    runs = LANE_TRIALS
    uff = rng.standard_normal((runs, 2, sim.n)) * np.linspace(0.0, 12.0, runs)[:, None, None]
    uff[3, 1, 40] = np.nan
    uff[5, 0, 200:] = np.inf
    noise, dist = sim.draw_noise(sim.rngs(range(runs)))

    def lanes(p, r, io):
        return trial_lanes_kernel(p, r, io, False)

    outs = _run_trial_kernels(sim, (lanes, trial_general_kernel), uff, noise, dist)
    for a, b in zip(*outs, strict=True):
        np.testing.assert_array_equal(a, b)  # NaN where NaN, bit for bit elsewhere
    assert np.isnan(outs[0][0][3]).any() and outs[0][2].any() and not outs[0][2].all()


def test_batched_noise_stream_seeding_is_numpys(rng):
    """``seeding.pcg64_spawn_states`` (the vector environment's run starts) against NumPy's own
    ``PCG64(SeedSequence(seed).spawn(2)[c])`` for many seeds, the ends of the range included,
    and the same draws afterwards; seeds out of range are refused."""
    from stage_env import seeding
    from stage_env.seeding import MAX_SEED, pcg64_spawn_states
    from stage_env.simulate import NoiseStream

    seeds = [0, 1, 2, 12345, 2**31 - 1, 2**31, MAX_SEED - 1, *rng.integers(0, 2**31 - 1, 200)]
    meas, dist = pcg64_spawn_states(seeds)
    for s, m, d in zip(seeds, meas, dist, strict=True):
        ref = NoiseStream(int(s))
        assert m == ref.measurement.bit_generator.state
        assert d == ref.disturbance.bit_generator.state
    gen = np.random.Generator(np.random.PCG64(0))
    gen.bit_generator.state = meas[3]
    np.testing.assert_array_equal(gen.standard_normal(50), NoiseStream(12345).measurement.standard_normal(50))
    for bad in ([-1], [MAX_SEED]):
        with pytest.raises(ValueError, match="seeds must lie in"):
            pcg64_spawn_states(bad)
    # the compiled seeding (state words) and the Python-integer one give the same states
    assert seeding._spawn_states_python(seeds) == (meas, dist)
    words = seeding.pcg64_spawn_array(seeds)
    assert words.shape == (len(seeds), 2, 4) and words.dtype == np.uint64
    assert [int(w[0, 0]) << 64 | int(w[0, 1]) for w in words] == [m["state"]["state"] for m in meas]


@pytest.mark.parametrize("seed", [0, 12345, 2**32 - 1, 2**40])
def test_compiled_pcg64_normals_are_numpys(seed):
    """``seeding.pcg64_standard_normal`` (the vector environment's noise) draws NumPy's
    ``Generator(PCG64).standard_normal`` bit for bit from state words, and leaves the state
    NumPy's generator has after the same draws: 10^6 numbers, so that the ziggurat's rare
    branches (the tail, about 1 in 4000 draws, and the wedges) are taken many times; seeds
    beyond ``MAX_SEED`` go through NumPy's seeding."""
    from stage_env.seeding import pcg64_spawn_array, pcg64_standard_normal
    from stage_env.simulate import NoiseStream

    words = pcg64_spawn_array([seed])[0]
    out = np.empty((2, 500_000))
    pcg64_standard_normal(words[0], out, 0.25)
    pcg64_standard_normal(words[1], out[:1, :7], 1.0)
    ref = NoiseStream(seed)
    expect = ref.measurement.standard_normal((2, 500_000)) * 0.25
    np.testing.assert_array_equal(out[1], expect[1])
    np.testing.assert_array_equal(out[0, 7:], expect[0, 7:])
    np.testing.assert_array_equal(out[0, :7], ref.disturbance.standard_normal(7))
    assert (np.abs(expect) > 0.25 * 3.6541528853610088).any()  # the tail branch was taken
    for row, gen in ((words[0], ref.measurement), (words[1], ref.disturbance)):
        st = gen.bit_generator.state["state"]
        assert (int(row[0]) << 64 | int(row[1])) == st["state"]
        assert (int(row[2]) << 64 | int(row[3])) == st["inc"]


def test_a_q_extension_longer_than_the_work_arrays_room_runs_as_on_the_batch_path():
    """A Q at 60 Hz (below the action map's 100 Hz) extends the trial by more samples than the
    fused step's work arrays keep room for (``records.Scratch``): the step filters in arrays of
    its own and gives the batch path's numbers, every metric of 8 iterations to 1e-12 (4 runs,
    one with the slow Q, so the 8-lane filter runs it)."""
    from stage_env.qfilter import pad_length, tail_length

    t = load_task("circle-200hz")
    g = default_params(t, "ilc+nlccilc")
    slow = GainSet(**{**g.to_dict(), "q_cutoff_hz": 60.0})
    runs = [LearningRun(Simulator(t), "ilc+nlccilc", [3, 4, 5, 6]) for _ in range(2)]
    runs[1].engine.fused = False
    hist = [[r.step([g, slow, g, g]) for _ in range(8)] for r in runs]
    room = runs[0].engine._scratch.ext.shape[1] - runs[0].engine.sim.n
    assert pad_length(4) + tail_length(60.0, 4, 20000.0) > room  # the step's own arrays
    for it, (a, b) in enumerate(zip(*hist, strict=True)):
        for key in a:
            np.testing.assert_allclose(a[key], b[key], rtol=1e-12, atol=1e-15,
                                       err_msg=f"{key} at iteration {it}")


@pytest.mark.parametrize("task, scheme", [("circle-200hz", "ilc+nlccilc"), ("square", "ilc+ccilc"),
                                          ("lissajous", "ilc+nlccilc")])
def test_one_engine_three_paths_give_the_same_learning_runs(task, scheme):
    """The learning engine's fused step (every path kind), its batch path of compiled
    pieces and its plain references (``Simulator(fast=False)``: NumPy update and generators,
    the scalar trial recursion, NumPy's nearest point) give the same learning runs: every
    metric of every iteration to 1e-10 relative, with disturbance, a run
    with its own gain set, one of the iteration-varying law (``decay_iteration``), and one
    that diverges and is frozen (its metrics those of the trial it diverged in, its input
    zero)."""
    from stage_env.engine import LearningEngine
    from stage_env.tasks import task_from_dict

    t = task_from_dict({"trajectory": {"kind": "lissajous", "amp_x_um": 4.0, "amp_y_um": 3.0,
                                       "freq_x_hz": 100.0, "freq_y_hz": 200.0, "periods": 3}}
                       ) if task == "lissajous" else load_task(task)
    t = t.with_overrides(noise={"disturbance_std_v": 0.01})
    sims = [Simulator(t), Simulator(t), Simulator(t, fast=False)]
    # the Lissajous task has no tables: it borrows the same stage's circle-200hz defaults
    # rather than designing its own (a design is not what this test is about)
    g = default_params(load_task("circle-200hz") if task == "lissajous" else t, scheme)
    wild = GainSet(**{**g.to_dict(), "kp": (20.0, 20.0), "kd": (20.0, 20.0), "kp_eps": 50.0,
                      "kd_eps": 50.0, "q_cutoff_hz": 5000.0})
    gains = [g, g, wild, g.replace(decay_iteration=4)]  # the last: the iteration-varying law
    runs = [LearningRun(sim, scheme, [3, 4, 5, 6]) for sim in sims]
    runs[1].engine.fused = False  # the batch path with the compiled pieces
    assert [r.engine.fused for r in runs] == [True, False, False]
    hist = [[r.step(gains) for _ in range(12)] for r in runs]
    for a, b in ((0, 2), (1, 2)):
        for it, (ma, mb) in enumerate(zip(hist[a], hist[b], strict=True)):
            for key in ma:
                np.testing.assert_allclose(ma[key], mb[key], rtol=1e-10, atol=1e-14,
                                           err_msg=f"{key} at iteration {it}, paths {a}, {b}")
    assert hist[0][-1]["diverged"].tolist() == [False, False, True, False]
    frozen = [h["contour_rms_um"][2] for h in hist[0] if h["diverged"][2]]
    assert len(frozen) >= 2 and len(set(frozen)) == 1
    assert not runs[0].u[2].any()
    assert isinstance(runs[0].engine, LearningEngine)


def test_no_function_of_the_package_takes_more_than_ten_parameters():
    """The engine's state travels as named records (``stage_env.records``): no function or
    kernel of ``stage_env`` takes more than ten parameters (``self`` not counted)."""
    import ast
    from pathlib import Path

    import stage_env

    long = []
    for path in Path(stage_env.__file__).parent.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                a = node.args
                names = [x.arg for x in a.posonlyargs + a.args + a.kwonlyargs]
                n = len(names) - (names[:1] in (["self"], ["cls"])) + (a.vararg is not None)
                if n > 10:
                    long.append(f"{path.name}:{node.name} ({n})")
    assert not long, long


@pytest.mark.parametrize("scheme", ["ilc", "noilc"])
def test_the_iteration_varying_law_is_the_stated_rule_in_the_engine(scheme):
    """``u_i = u_{i-1} + g_i (F(u_{i-1}, e_{i-1}) - u_{i-1})``, ``g_i = min(1, k0 / i)``: the
    engine's inputs equal the rule written out with the constant law's update ``F``
    (``schemes.learning_update``, ``noilc.norm_optimal_update``) and the simulator's trials,
    and differ from the constant law's from iteration ``k0 + 1`` on."""
    from stage_env.noilc import nominal_processes, norm_optimal_update
    from stage_env.schemes import learning_update

    sim = Simulator(load_task("circle-200hz").with_overrides(trajectory={"periods": 2}))
    k0 = 2
    params = default_params(load_task("circle-200hz"), scheme).replace(decay_iteration=k0)
    run = LearningRun(sim, scheme, [7])
    const = LearningRun(sim, scheme, [7])
    streams = sim.rngs([7])
    procs = nominal_processes(sim.model) if scheme == "noilc" else None
    u = np.zeros((1, 2, sim.n))
    rec = None
    for i in range(6):
        if rec is not None:
            e, eps, d = sim.errors(rec)
            if procs:
                f = norm_optimal_update(scheme, procs, u[0], e[0][:, 1:], d[0][:, 1:], params,
                                        sim.fs_hz, sim.q_period)[None]
            else:
                f = learning_update(scheme, params, u, e, eps, d, fs_hz=sim.fs_hz,
                                    period=sim.q_period)
            u = u + min(1.0, k0 / i) * (f - u)
        rec = sim.trial(u, *sim.draw_noise(streams))
        sim.metrics(rec)
        run.step(params if i else None)
        const.step(params.replace(decay_iteration=0) if i else None)
        np.testing.assert_allclose(run.u, u, rtol=0, atol=1e-10 * max(np.abs(u).max(), 1e-12))
        assert np.array_equal(run.u, const.u) == (i <= k0)
