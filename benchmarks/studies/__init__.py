"""Studies: one-off questions the project asked of itself, each answered; the commands users run
(``paper``, ``leaderboard``, ``speed``, ``sweep``, ``tuners``, ``rl``, ``default_tables``) are
the modules of ``benchmarks`` itself. Each study's module docstring says how it is run; its
result, with the command, is in ``benchmarks/README.md`` or ``docs/results.md``.

- ``static_bound``: how low can static PD gains rank within the robust condition, with the
  truth plant in hand? 0.79x the defaults' ranked score on ``circle-200hz`` (Q of order 6) and
  0.84x on ``square``, 2.6x and 5.5x the noise floor; a tuner on the nominal model reaches
  0.84x and 0.83x (benchmarks/README.md, "How far static gains go").
- ``schedule_bound``: what does a two-phase gain schedule add to static gains within the
  condition? Nothing on the PD law: the error is on its plateau by iteration 20, and the
  late set's plateau sets the score (benchmarks/README.md, "What a schedule adds").
- ``lead``: does a learning function with more preview pay? No: at most 2 % less predicted
  error, and no higher Q cutoff that predicts less error; the condition's limit is at the
  unmodelled mode, which a phase advance does not change (docs/results.md, "A lead").
- ``error_location``: where does the error of a run sit, per period and per harmonic? On
  ``circle-200hz`` (default ``ilc``) in the window: a broadband part of about 1.8x the floor
  (gauge noise fed back) and the 800 Hz harmonic at Q's cutoff; on ``square`` the corners'
  harmonics above the fifth (docs/results.md, "Where the error sits").
- ``long_analysis``: does the matrix-free analysis agree with dense LAPACK on a long trial?
  ``norm2`` to 12 digits and ``rho`` to 5e-4 (below the dense value), 123x faster at 8000 x
  8000 (benchmarks/README.md, "Matrix-free convergence analysis on long trials").
- ``law_speed``: what does the learning law cost, compared between two trees? (the table of
  benchmarks/README.md, "The learning law's cost").
- ``vec_load``: how fast is the native vector environment beside another multi-threaded
  process, per thread mode? The default ``auto`` holds 0.99x of all threads alone and
  0.33-0.37x beside a 2-thread BLAS process, where ``all`` drops to 0.26-0.28x
  (benchmarks/README.md, "The vector environment alone and beside other work").
"""
