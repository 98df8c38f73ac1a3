"""Write the named tasks' ``[gains."<scheme>"]`` tables from the design rule.

The tables in ``stage_env/task_specs/*.toml`` are what ``stage_env.design.design_gains`` gives for
each task's nominal model (``tests/test_design.py`` checks that they are). After a change to the
rule, its candidates or a task, regenerate them::

    python -m benchmarks.default_tables          # print what would change
    python -m benchmarks.default_tables --write  # rewrite the tables in place (atomically)

Everything from the ``# Default gains per scheme`` comment to the end of each file is replaced.
"""

from __future__ import annotations

import argparse
import difflib
from pathlib import Path

from stage_env.atomic import atomic_write
from stage_env.design import design_ilc, design_weights, split_gains
from stage_env.model import Model
from stage_env.registry import scheme_names
from stage_env.tasks import load_task

SPECS = Path(__file__).resolve().parents[1] / "stage_env" / "task_specs"
NAMED = ("circle-200hz", "circle-5hz", "square")
SCHEMES = scheme_names("pd")
WEIGHTS = scheme_names("norm_optimal")
MARKER = "# Default gains per scheme"
HEADER = """# Default gains per scheme: what the design rule gives for this task (stage_env/design.py:
# PD gains, an integral term, a Q cutoff and order that converge monotonically with a margin for
# every truth plant of its uncertainty class, ranked by the error predicted after 30 trials, the
# best-predicted simulated on the nominal model; a test checks that these tables equal the rule's
# output; python -m benchmarks.default_tables --write regenerates them). They hold over 200
# iterations on the task's truth plant (README, 'Default gains'). The reference laws' weights
# (noilc, ccnoilc) are design_weights' (README, 'Reference laws').
"""


def _value(v) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def tables(name: str) -> str:
    """The TOML text of task ``name``'s designed tables, the header comment first."""
    task = load_task(name)
    model = Model.of(task.with_nominal_truth())
    designed = design_ilc(model).gains  # one design, split for each PD-type scheme
    out = [HEADER]
    for scheme in SCHEMES + WEIGHTS:
        out.append(f'\n[gains."{scheme}"]\n')
        params = (design_weights(model, scheme) if scheme in WEIGHTS else split_gains(designed, scheme))
        for key, v in params.to_dict().items():
            if key == "tuning":
                continue
            out.append(f"{key} = {_value(v)}\n")
    return "".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help="rewrite the task files in place")
    args = ap.parse_args(argv)
    for name in NAMED:
        path = SPECS / f"{name}.toml"
        old = path.read_text()
        head = old.split(MARKER)[0].rstrip("\n") + "\n\n"
        new = head + tables(name)
        if args.write:
            if new != old:
                atomic_write(path, new)
            print(f"{path.name}: {'rewritten' if new != old else 'unchanged'}")
        else:
            print("".join(difflib.unified_diff(old.splitlines(True), new.splitlines(True),
                                               str(path), str(path))) or f"{path.name}: unchanged")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
