"""`allsource bench --startup`: how long the command line takes to answer.

The wall time of `allsource --help`, `allsource --version` and `allsource run --help`,
each a fresh process of the installed command, beside the interpreter's own start
(`python -c pass`: the floor no command line goes under) and the machine anchor
(bench_raw.machine_anchor: how fast the machine is right now). The cases are
interleaved, so a busy moment of a shared machine hits them alike. As an installed
package runs: with its bytecode cached (pip compiles it at install; a warm-up run writes it
for an editable install, PYTHONDONTWRITEBYTECODE lifted). Also which of the heavy libraries
each case imports: none, by the rule at the top of allsource/cli.py.
"""

from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

# what `--help` must not pay for: the commands import them when they run
HEAVY = ("gtsam", "numpy", "scipy", "matplotlib", "plotly", "pyarrow", "pandas", "pydantic", "rich")

CASES = {"help": ["--help"], "version": ["--version"], "run_help": ["run", "--help"]}


def allsource_command() -> list[str]:
    """The installed `allsource` beside this interpreter (a venv's bin/), else on PATH."""
    beside = Path(sys.executable).parent / "allsource"
    found = str(beside) if beside.is_file() else shutil.which("allsource")
    if found is None:
        raise FileNotFoundError("no installed `allsource` command (pip install . in the checkout)")
    return [found]


def heavy_imports(args: list[str]) -> list[str]:
    """The HEAVY libraries a fresh `allsource ARGS` imports (python -X importtime)."""
    code = f"import sys; sys.argv = ['allsource', *{args!r}]; from allsource.cli import app; app()"
    p = subprocess.run([sys.executable, "-X", "importtime", "-c", code], capture_output=True, text=True,
                       timeout=120)
    names = {line.split("|")[-1].strip() for line in p.stderr.splitlines() if line.startswith("import time:")}
    return sorted(h for h in HEAVY if h in names)


# as a user's shell runs it: bytecode written once and then read, not compiled at every start
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def _wall(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True, timeout=120, env=ENV)
    return time.perf_counter() - t0


def _stats(xs: list[float]) -> dict:
    xs = sorted(xs)
    return {"median_s": statistics.median(xs), "p90_s": xs[int(0.9 * (len(xs) - 1))], "min_s": xs[0],
            "max_s": xs[-1], "n": len(xs)}


def run_startup(repeats: int = 20, echo=print) -> dict:
    from .bench_raw import machine_anchor
    exe = allsource_command()
    cmds = {"python": [sys.executable, "-c", "pass"], **{k: exe + a for k, a in CASES.items()}}
    anchor_before = machine_anchor()
    for cmd in cmds.values():   # warm the file cache and write the bytecode
        _wall(cmd)
    times: dict[str, list[float]] = {k: [] for k in cmds}
    for _ in range(repeats):
        for k, cmd in cmds.items():
            times[k].append(_wall(cmd))
    anchor_after = machine_anchor()
    where = "beside the interpreter" if Path(exe[0]).parent == Path(sys.executable).parent else "on PATH"
    rep = {"command": f"allsource ({where})", "repeats": repeats, "bytecode": "cached (PYTHONDONTWRITEBYTECODE lifted)",
           "wall": {k: _stats(v) for k, v in times.items()},
           "heavy_imports": {k: heavy_imports(a) for k, a in CASES.items()},
           "machine": {"anchor_before": anchor_before, "anchor_after": anchor_after}}
    for k, st in rep["wall"].items():
        echo(f"{k:9s} median {st['median_s']:.3f} s, p90 {st['p90_s']:.3f} s, min {st['min_s']:.3f} s"
             + (f"; imports {', '.join(rep['heavy_imports'][k]) or 'none of ' + '/'.join(HEAVY)}" if k in CASES
                else " (the interpreter alone)"))
    echo(f"machine anchor (raw GTSAM IMU + GPS, fixed lag) p50 {anchor_before['update_cpu_p50_ms']:.2f} ms "
         f"before, {anchor_after['update_cpu_p50_ms']:.2f} ms after")
    return rep
