"""The paper's experiments (SPEC section 5): PI, ILC, ILC & CCILC, ILC & nonlinear CCILC on
``circle-5hz``, ``circle-200hz`` and ``square``; tables, figures and a finding-by-finding check.

Run with ``stage-ilc paper --out DIR`` (or ``python -m benchmarks.paper DIR``). Writes
``paper.md``, ``paper.csv``, ``paper.json`` and PNG figures into DIR, each atomically.
"""

from __future__ import annotations

import csv
import io
import json
import sys
from pathlib import Path

import numpy as np

from stage_env.atomic import atomic_write
from stage_env.contour import contour_error
from stage_env.schemes import SCHEMES
from stage_env.simulate import Simulator, learning_run

TASKS = ("circle-5hz", "circle-200hz", "square")
LABELS = {"pi": "PI", "ilc": "ILC", "ilc+ccilc": "ILC & CCILC", "ilc+nlccilc": "ILC & nonlinear CCILC"}


def _savefig(fig, path: Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write(path, buf.getvalue())


def run_experiments(iterations: int = 30, seeds=(0, 1, 2), progress: bool = False) -> dict:
    """All runs; returns ``{task: {scheme: RunHistory}}``."""
    from tqdm import tqdm

    combos = [(t, s) for t in TASKS for s in SCHEMES]
    out: dict = {}
    sims = {t: Simulator(t) for t in TASKS}
    bar = tqdm(combos, desc="paper", disable=not progress, file=sys.stderr)
    for task, scheme in bar:
        bar.set_postfix_str(f"{task} {scheme}")
        out.setdefault(task, {})[scheme] = learning_run(
            task, scheme, iterations=iterations, seeds=list(seeds), sim=sims[task]
        )
    return out


def rows(results: dict) -> list[dict]:
    table = []
    for task, per in results.items():
        for scheme, h in per.items():
            f = h.final()
            table.append({
                "task": task,
                "scheme": scheme,
                "contour_rms_nm": 1e3 * float(f["contour_rms_um"].mean()),
                "contour_max_nm": 1e3 * float(f["contour_max_um"].mean()),
                "contour_rms_measured_nm": 1e3 * float(f["contour_rms_measured_um"].mean()),
                "contour_max_measured_nm": 1e3 * float(f["contour_max_measured_um"].mean()),
                "noise_floor_nm": 1e3 * h.noise_floor_um,
                "ratio_to_floor": float(f["contour_rms_um"].mean()) / h.noise_floor_um,
                "diverged": bool(h.diverged.any()),
            })
    return table


def _ordered_iterations(results: dict, task: str, order: tuple[str, ...]) -> list[int]:
    """Iterations (>= 1) at which the mean true contour RMS is strictly ordered as ``order``
    (best first)."""
    curves = [results[task][s].metrics["contour_rms_um"].mean(axis=1) for s in order]
    n = len(curves[0])
    return [i for i in range(1, n) if all(a[i] < b[i] for a, b in zip(curves, curves[1:], strict=False))]


def _spans(its: list[int]) -> str:
    if not its:
        return "none"
    spans, lo = [], its[0]
    for a, b in zip(its, [*its[1:], None], strict=True):
        if b != a + 1:
            spans.append(f"{lo}" if lo == a else f"{lo}-{a}")
            lo = b
    return ", ".join(spans)


def findings(table: list[dict], results: dict | None = None) -> list[tuple[str, bool, str]]:
    """The paper's stated findings, each checked against this simulation.

    ``results`` (the learning histories) lets the text say at which iterations an ordering
    holds; the verdict itself is taken at the final iteration of the table.
    """
    r = {(row["task"], row["scheme"]): row["contour_rms_nm"] for row in table}
    out = []
    hi = [r[("circle-200hz", s)] for s in SCHEMES]
    ok = all(v * 10 <= hi[0] for v in hi[1:])
    out.append((
        "At 200 Hz every learning scheme beats PI by far (>= 10x in true contour RMS)",
        ok,
        "PI lags the 200 Hz circle by a large phase (the closed-loop bandwidth is far below "
        "it); a learned feedforward removes the repeating error, so this is what physics "
        "guarantees." if ok else "A learning scheme did not reach 10x: see the iteration plot.",
    ))
    order = ("ilc+nlccilc", "ilc+ccilc", "ilc")
    for task, label in (("circle-200hz", "At 200 Hz"), ("square", "On the square")):
        held = hi[3] < hi[2] < hi[1] if task == "circle-200hz" else (
            r[(task, order[0])] < r[(task, order[1])] < r[(task, order[2])])
        when = _spans(_ordered_iterations(results, task, order)) if results else "not computed"
        if task == "circle-200hz":
            why = (
                f"The ordering holds at iterations {when}. The cross-coupled term adds "
                "learning gain along the path normal, so ILC & CCILC (and more so the nonlinear "
                "gain, which raises that gain where the contour error is large) removes the "
                "error faster in the first iterations, as the paper reports. Later the "
                "last-period error of every scheme rises again and falls (a learning transient "
                "that travels through the trial: it is there with truth = nominal and no noise "
                "too, so it is not noise or model error) although norm2(M) < 1: the certificate "
                "bounds the whole-trial input error ||u_i - u*||, which does fall monotonically, "
                "not the contour error of the last period. The faster schemes reach that "
                "transient sooner, so which one is ahead depends on the iteration you stop at."
                if not held else
                f"The ordering holds at iterations {when}: the cross-coupled term adds learning "
                "gain along the path normal, and the nonlinear gain more where the error is "
                "large, so the contour error falls faster."
            )
        else:
            why = (
                f"The ordering holds at iterations {when}. At the corners the tracking errors "
                "of the two axes are large and of opposite effect on the contour; CCILC learns "
                "along the path normal directly, and the nonlinear gain raises that learning "
                "where the contour error is large (the corners)."
                + ("" if held else " At the final iteration it does not: see the iteration plot.")
            )
        out.append((f"{label} ILC & nonlinear CCILC < ILC & CCILC < ILC", held, why))
    lo = [r[("circle-5hz", s)] for s in SCHEMES]
    little = all(v >= lo[0] / 2 for v in lo[1:])
    out.append((
        "At 5 Hz the learning schemes bring little over PI",
        little,
        "PI already tracks a 5 Hz circle to within a few nm (a few times the noise floor). "
        "What remains is at low frequency, where a feedforward at the plant input barely "
        "moves the stage (with integral PI the process sensitivity vanishes at DC, so "
        "|1 - L P| = 1 there for any PD learning function and learning is slow), and the "
        "contour error is mostly below the nonlinear gain's threshold delta, which leaves the "
        "nonlinear gain little to do. Learning roughly halves the error by iteration 10, then "
        "the learning transient described at 200 Hz brings it back to about PI's level or a "
        "little above by iteration 30 (noise-free runs do the same, so it is not the noise)."
        if little
        else "Learning gave a large gain at 5 Hz.",
    ))
    return out


def markdown(table: list[dict], found, iterations: int, seeds) -> str:
    lines = [
        "# The paper's experiments, simulated",
        "",
        f"True and measured contour error after {iterations} learning iterations, mean over "
        f"seeds {list(seeds)}, over the last period of each trial, on the `paper-stage` truth "
        "plant (1 % coupling, Bouc-Wen hysteresis, 2 kHz mode, 5 nm gauge noise). Produced by "
        "`stage-ilc paper`.",
        "",
        "| task | scheme | RMS true (nm) | max true (nm) | RMS measured (nm) | max measured (nm) "
        "| noise floor (nm) | RMS / floor |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in table:
        lines.append(
            f"| {row['task']} | {LABELS[row['scheme']]} | {row['contour_rms_nm']:.2f} | "
            f"{row['contour_max_nm']:.2f} | {row['contour_rms_measured_nm']:.2f} | "
            f"{row['contour_max_measured_nm']:.2f} | {row['noise_floor_nm']:.3f} | "
            f"{row['ratio_to_floor']:.1f} |"
        )
    lines += ["", "## The paper's findings, one by one", ""]
    for text, ok, why in found:
        lines.append(f"- **{text}**: {'reproduced' if ok else 'not reproduced'}. {why}")
    return "\n".join(lines) + "\n"


def figures(results: dict, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    colors = {"pi": "tab:gray", "ilc": "tab:blue", "ilc+ccilc": "tab:orange",
              "ilc+nlccilc": "tab:green"}
    for task, per in results.items():
        sim = Simulator(task)
        m = sim.measure
        fig, ax = plt.subplots(1, 3, figsize=(15, 4.6))
        ref = sim.reference[:, m]
        ax[0].plot(ref[0], ref[1], "k--", lw=1, label="reference")
        t_ms = 1e3 * np.arange(m.stop - m.start) / sim.path.fs_hz
        for scheme, h in per.items():
            pos = h.last.position[0][:, m]
            ce = contour_error(sim.path, pos)
            scale = 0.5 * float(np.ptp(ref[0])) / max(float(np.abs(ce.eps).max()), 1e-9) / 10
            shown = ce.nearest - scale * ce.eps * ce.direction
            ax[0].plot(shown[0], shown[1], color=colors[scheme], lw=1, label=LABELS[scheme])
            ax[1].plot(t_ms, 1e3 * ce.eps, color=colors[scheme], lw=1, label=LABELS[scheme])
            trk = 1e3 * (ref - pos)
            ax[2].plot(t_ms, trk[0], color=colors[scheme], lw=1)
            ax[2].plot(t_ms, trk[1], color=colors[scheme], lw=1, ls=":")
        ax[0].set_title(f"{task}: contours (error magnified per scheme)")
        ax[0].set_aspect("equal")
        ax[0].set_xlabel("x (um)")
        ax[0].set_ylabel("y (um)")
        ax[0].legend(fontsize=7)
        ax[1].set_title("contour error, last period (seed 0)")
        ax[1].set_xlabel("t (ms)")
        ax[1].set_ylabel("eps (nm)")
        ax[1].set_yscale("symlog", linthresh=1.0)
        ax[2].set_title("tracking errors x (solid), y (dotted)")
        ax[2].set_xlabel("t (ms)")
        ax[2].set_ylabel("e (nm)")
        ax[2].set_yscale("symlog", linthresh=1.0)
        fig.tight_layout()
        p = out / f"paper_{task}.png"
        _savefig(fig, p)
        plt.close(fig)
        paths.append(p)
    fig, ax = plt.subplots(1, len(results), figsize=(5 * len(results), 4))
    for a, (task, per) in zip(np.atleast_1d(ax), results.items(), strict=True):
        for scheme, h in per.items():
            rms = 1e3 * h.metrics["contour_rms_um"].mean(axis=1)
            a.semilogy(rms, color=colors[scheme], label=LABELS[scheme])
        a.axhline(1e3 * h.noise_floor_um, color="k", ls=":", label="noise floor")
        a.set_title(task)
        a.set_xlabel("iteration")
        a.set_ylabel("true contour RMS (nm)")
    np.atleast_1d(ax)[0].legend(fontsize=7)
    fig.tight_layout()
    p = out / "paper_iterations.png"
    _savefig(fig, p)
    plt.close(fig)
    paths.append(p)
    return paths


def run_paper(out_dir: str | Path = "paper-out", iterations: int = 30, seeds=(0, 1, 2),
              progress: bool = False) -> dict:
    """Run everything and write the outputs; returns the table and findings."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = run_experiments(iterations, seeds, progress)
    table = rows(results)
    found = findings(table, results)
    atomic_write(out / "paper.md", markdown(table, found, iterations, seeds))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(table[0]))
    w.writeheader()
    w.writerows(table)
    atomic_write(out / "paper.csv", buf.getvalue())
    doc = {"iterations": iterations, "seeds": list(seeds), "table": table,
           "findings": [{"finding": t, "reproduced": ok, "why": why} for t, ok, why in found]}
    atomic_write(out / "paper.json", json.dumps(doc, indent=2))
    figs = figures(results, out)
    if progress:
        print(f"wrote {out / 'paper.md'}, paper.csv, paper.json and {len(figs)} figures",
              file=sys.stderr)
    return doc


if __name__ == "__main__":  # pragma: no cover
    run_paper(sys.argv[1] if len(sys.argv) > 1 else "paper-out", progress=True)
