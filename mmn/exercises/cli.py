"""``python -m mmn exercises strip|extract|list|check|grade``: student copies, the exercises alone
(an assignment), the exercises of notebooks, grading one notebook (fast: its exercises only; ``--full``: every cell) and a folder of students'
notebooks into a gradebook."""

from __future__ import annotations

import argparse

from ..errors import ConfigError
from ..utils import run_stage, write_json_atomic
from .grading import check_notebook, grade_folder, grade_notebook
from .notebooks import _notebook_paths, _read_notebook, extract, list_exercises, strip


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    p = argparse.ArgumentParser(
        prog=prog or "python -m mmn.exercises",
        description="Exercises of the notebooks: student copies, grading a notebook, grading a class.")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("strip", help="write student copies (solutions replaced, hidden tests removed)")
    s.add_argument("notebooks", nargs="+", help="notebooks or folders of notebooks (e.g. notebooks)")
    s.add_argument("--out", required=True, help="folder for the student copies (not the source folder)")
    x = sub.add_parser("extract", help="write the exercises alone (an assignment that grades in seconds)")
    x.add_argument("notebooks", nargs="+", help="notebooks or folders of notebooks")
    x.add_argument("--out", required=True, help="folder for the exercise notebooks (not the source folder)")
    c = sub.add_parser("check", help="grade notebooks: their exercises only (seconds), or --full")
    c.add_argument("notebooks", nargs="+", help="notebooks (or folders) to grade")
    c.add_argument("--full", action="store_true", help="execute every cell of the notebook (minutes)")
    c.add_argument("--source", default=None,
                   help="the instructor's notebook (or folder) whose check cells are run (default: the kit's)")
    c.add_argument("--seed", type=int, default=None, help="the hidden cases' seed ($MMN_GRADING_SEED)")
    c.add_argument("--timeout", type=int, default=None, help="seconds per cell (default 120, --full 600)")
    c.add_argument("--preset", default=None, help="--full: MMN_PRESET for the kernel (default: the environment's)")
    c.add_argument("--kernel", default=None, help="Jupyter kernel name (default: the notebook's)")
    c.add_argument("--output", default=None, help="--full: save the executed notebook here (one notebook only)")
    c.add_argument("--json", default=None, help="write the reports as JSON to this file")
    g = sub.add_parser("grade", help="grade a folder of students' notebooks into a gradebook (CSV/JSON)")
    g.add_argument("submissions", help="folder: <student>/<notebook>.ipynb or nbgrader's submitted/ layout")
    g.add_argument("--source", default=None, help="folder of the instructor's notebooks (default: the kit's)")
    g.add_argument("--out", required=True, help="gradebook file (.csv, .json, or no suffix for both)")
    g.add_argument("--seed", type=int, default=None, help="the hidden cases' seed ($MMN_GRADING_SEED)")
    g.add_argument("--timeout", type=int, default=120, help="seconds per cell")
    g.add_argument("--no-progress", dest="progress", action="store_false")
    ls = sub.add_parser("list", help="list the exercises of notebooks")
    ls.add_argument("notebooks", nargs="+")
    a = p.parse_args(argv)

    if a.command == "strip":
        for r in strip(a.notebooks, a.out):
            what = (f"{r['exercises']} exercises, {r['cells_stripped']} cells stripped" if r["cells_stripped"]
                    else "no exercises: copied unchanged")
            print(f"{r['notebook']} -> {r['output']} ({what})")
        return 0
    if a.command == "extract":
        for r in extract(a.notebooks, a.out):
            print(f"{r['notebook']} -> {r['output']} ({r['exercises']} exercises)")
        return 0
    if a.command == "list":
        for path in _notebook_paths(a.notebooks):
            print(path)
            for e in list_exercises(_read_notebook(path)):
                cells = "/".join(str(e[r]) for r in ("prompt", "solution", "check", "answer") if e[r] is not None)
                print(f"  {e['id']:<24} {e['kind']:<6} {e['points']:g} pt  cells {cells}  {e['title']}")
        return 0
    if a.command == "grade":
        rows = grade_folder(a.submissions, a.source, a.out, timeout=a.timeout, seed=a.seed, show_progress=a.progress)
        students = sorted({r["student"] for r in rows})
        for st in students:
            mine = [r for r in rows if r["student"] == st and r["kind"] == "auto"]
            print(f"{st}: {sum(float(r['points']) for r in mine):g} of {sum(r['max_points'] for r in mine):g} points "
                  f"(auto-graded; written answers for a person)")
        print(f"gradebook: {a.out}")
        return 0
    paths = _notebook_paths(a.notebooks)
    if a.output and (len(paths) != 1 or not a.full):
        raise ConfigError("--output needs --full and exactly one notebook")
    reports = []
    for path in paths:
        if a.full:
            rep = check_notebook(path, a.timeout or 600, a.preset, a.kernel, a.output)
        else:
            source = a.source
            if source is not None and not str(source).endswith(".ipynb"):
                source = f"{source}/{path.name}"
            rep = grade_notebook(path, source, timeout=a.timeout or 120, seed=a.seed, kernel_name=a.kernel)
        print(rep.format(), flush=True)
        reports.append(rep)
    if a.json:
        write_json_atomic(a.json, [r.to_dict() for r in reports])
    return 0 if all(r.ok for r in reports) else 1


if __name__ == "__main__":
    raise SystemExit(run_stage(main, "exercises"))
