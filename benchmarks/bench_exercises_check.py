"""How long ``python -m mmn exercises check`` takes to grade a student's notebook: its exercises only
(the default, fast) and, with ``--full``, every cell (the tiny preset), in one run.

    python benchmarks/bench_exercises_check.py                        # every notebook, fast only
    python benchmarks/bench_exercises_check.py --notebooks 03_mining --full

Each notebook is first stripped (``exercises strip``: a blank student copy), then graded by the
command line in a fresh process, as an instructor runs it: the wall time includes starting Python,
the kernel and importing the kit.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _time(args: list[str], env: dict) -> tuple[float, int]:
    t0 = time.perf_counter()
    rc = subprocess.run([sys.executable, "-m", "mmn", "exercises", *args], env=env,
                        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode
    return time.perf_counter() - t0, rc


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--notebooks", nargs="*", default=None, help="notebook stems (default: every one with exercises)")
    p.add_argument("--full", action="store_true", help="also time --full (whole notebook, tiny preset)")
    args = p.parse_args(argv)
    from mmn import exercises as X
    import nbformat

    paths = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
    paths = [q for q in paths if X.list_exercises(nbformat.read(q, as_version=4))
             and (args.notebooks is None or q.stem in args.notebooks)]
    env = {**os.environ, "MMN_PRESET": "tiny", "PYTHONPATH": str(ROOT)}
    print(f"{'notebook':<24}{'exercises':>10}{'fast s':>9}" + (f"{'full s':>9}" if args.full else ""))
    with tempfile.TemporaryDirectory() as tmp:
        X.strip(paths, tmp)
        for q in paths:
            blank = Path(tmp) / q.name
            n = sum(e["kind"] == "auto" for e in X.list_exercises(nbformat.read(q, as_version=4)))
            fast, rc = _time(["check", str(blank)], env)
            assert rc == 1, "a blank copy must fail its checks"
            line = f"{q.stem:<24}{n:>10}{fast:>9.1f}"
            if args.full:
                full, _ = _time(["check", "--full", str(blank)], env)
                line += f"{full:>9.1f}"
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
