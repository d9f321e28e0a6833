"""Re-execute notebooks in place for committing: on a preset (default ``small``), without saving the
widget state of the run (``tests/test_exercises.py`` refuses a committed one).

    python notebooks/execute.py 06_localization.ipynb 07_failure_analysis.ipynb   # from anywhere
    python notebooks/execute.py --preset tiny 01_lidar_map.ipynb

nbclient mimics an ipywidgets ``Output`` widget only while it saves the widget state (without it,
notebook 07's frame browser raises a ``KeyError`` in ``nbclient/output_widget.py``; with it, the run
can hang). Here no widget is mimicked, so what an ``Output`` widget shows when the cell runs is
recorded as the cell's own output: what a static rendering of the notebook (GitHub, nbviewer)
shows. Each notebook's wall time is printed.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def execute(path: Path, timeout: int = 7200) -> float:
    """Run every cell of ``path`` in a fresh kernel started in its folder and write it back."""
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3", store_widget_state=False,
                            resources={"metadata": {"path": str(path.parent)}})
    client.comm_open_handlers.pop("jupyter.widget", None)    # no Output widget is mimicked
    t0 = time.perf_counter()
    client.execute()
    nb.metadata.pop("widgets", None)
    tmp = path.with_name(f".{path.name}.tmp")
    nbformat.write(nb, tmp)
    os.replace(tmp, path)
    return time.perf_counter() - t0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python notebooks/execute.py", description=__doc__.split("\n\n")[0])
    p.add_argument("notebooks", nargs="+", help="notebook files (names are looked up in notebooks/ too)")
    p.add_argument("--preset", default="small", help="MMN_PRESET for the kernels (small)")
    p.add_argument("--timeout", type=int, default=7200, help="seconds per cell (7200)")
    args = p.parse_args(argv)
    os.environ["MMN_PRESET"] = args.preset
    for name in args.notebooks:
        path = Path(name) if Path(name).exists() else HERE / name
        print(f"{path.name}: {execute(path.resolve(), args.timeout):.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
