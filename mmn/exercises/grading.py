"""Grading: a notebook's exercises run on their own (seconds, no data), or the whole notebook run
end to end; a folder of students' notebooks graded into a gradebook.

**Fast grading** (:func:`grade_notebook`, the default of ``python -m mmn exercises check``): a
kernel runs only, for every auto-graded exercise of the *source* notebook, the submission's
solution cell and the source's check cell -- hidden tests included, as ``nbgrader autograde``
restores them -- with ``$MMN_GRADING_SEED`` set. Exercises are self-contained (their solution
cells import what they use; ``tests/test_exercises.py`` checks it), so nothing else of the notebook
is needed: no world, no dataset, no checkpoint. Points are nbgrader's: a check cell earns its
points when it runs without an error. Written answers are listed with their points for a person
to grade.

**Whole-notebook runs** (:func:`check_notebook`, ``check --full``) execute every cell, as
``nbgrader autograde`` or a student does.
"""

from __future__ import annotations

import copy
import csv
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable

from ..errors import ConfigError, MissingFileError
from ..utils import atomic_path, temporary_environ, write_json_atomic
from .base import GRADING_SEED_ENV
from .notebooks import _read_notebook, cell_role, list_exercises, ROLES


@dataclass
class ExerciseResult:
    id: str
    title: str
    passed: bool
    status: str        # "passed", "failed", "not attempted", "error in the solution cell", "not run",
    #                    "missing", "manual" (a written answer, for a person to grade)
    message: str = ""
    points: float = 0.0
    max_points: float = 0.0
    kind: str = "auto"


@dataclass
class NotebookReport:
    notebook: str
    preset: str | None
    exercises: list[ExerciseResult] = field(default_factory=list)
    other_errors: list[dict] = field(default_factory=list)    # {"cell", "ename", "evalue"}
    seconds: float = 0.0
    mode: str = "full"                                         # "fast" (exercises only) or "full"

    @property
    def ok(self) -> bool:
        return all(e.passed for e in self.exercises if e.kind == "auto") and not self.other_errors

    @property
    def points(self) -> float:
        return float(sum(e.points for e in self.exercises if e.kind == "auto"))

    @property
    def max_points(self) -> float:
        return float(sum(e.max_points for e in self.exercises if e.kind == "auto"))

    def to_dict(self) -> dict:
        d = asdict(self)
        d.update(ok=self.ok, points=self.points, max_points=self.max_points)
        return d

    def format(self) -> str:
        auto = [e for e in self.exercises if e.kind == "auto"]
        manual = [e for e in self.exercises if e.kind == "manual"]
        n_pass = sum(e.passed for e in auto)
        what = "exercises only" if self.mode == "fast" else f"preset {self.preset or 'default'}"
        lines = [f"{self.notebook} ({what}, {self.seconds:.0f} s): {n_pass} of {len(auto)} exercises passed, "
                 f"{self.points:g} of {self.max_points:g} points"
                 + (f" (+ {sum(e.max_points for e in manual):g} for written answers, graded by hand)" if manual else "")]
        for e in self.exercises:
            mark = "✓" if e.passed else ("·" if e.kind == "manual" else "✗")
            lines.append(f"  {mark} {e.id:<24} {e.status:<14} {e.points:g}/{e.max_points:g}  {e.title}")
            if e.kind == "auto" and not e.passed and e.message:
                lines.extend("      " + ln for ln in e.message.splitlines()[:14])
        if self.mode == "full":
            if self.other_errors:
                lines.append(f"  {len(self.other_errors)} other cell(s) raised an error:")
                for err in self.other_errors:
                    first = err["evalue"].splitlines()[0] if err["evalue"] else ""
                    lines.append(f"    cell {err['cell']}: {err['ename']}: {first}")
            else:
                lines.append("  every other cell ran")
        return "\n".join(lines)


def cell_errors(nb) -> dict[int, dict]:
    """``{cell index: {"ename", "evalue"}}`` of the code cells of an executed notebook that raised."""
    errs = {}
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        for out in cell.get("outputs", []):
            if out.get("output_type") == "error":
                errs[i] = {"cell": i, "ename": out.get("ename", ""), "evalue": out.get("evalue", "")}
                break
    return errs


def execute_notebook(nb, cwd: str | os.PathLike, timeout: int = 600, kernel_name: str | None = None,
                     env: dict | None = None):
    """Execute every cell (errors are recorded in the cells' outputs, execution goes on; a cell that
    times out is interrupted). Returns the executed notebook."""
    from nbclient import NotebookClient

    nb = copy.deepcopy(nb)
    kwargs = {"kernel_name": kernel_name} if kernel_name else {}
    client = NotebookClient(nb, timeout=timeout, allow_errors=True, interrupt_on_timeout=True,
                            resources={"metadata": {"path": str(cwd)}}, **kwargs)
    with temporary_environ(env):         # the kernel inherits this process's environment
        client.execute()
    return nb


def _result(e: dict, nb, errs: dict) -> ExerciseResult:
    """The result of one exercise of an executed notebook (cell indices in ``e`` point into ``nb``)."""
    if e["kind"] == "manual":
        return ExerciseResult(e["id"], e["title"], False, "manual", "a written answer: graded by a person",
                              0.0, e["points"], "manual")
    sol, chk = e["solution"], e["check"]
    ran = chk is not None and nb.cells[chk].get("execution_count") is not None
    fail = (lambda status, msg: ExerciseResult(e["id"], e["title"], False, status, msg, 0.0, e["points"]))
    if sol is not None and sol in errs:
        err = errs[sol]
        status = "not attempted" if err["ename"] == "NotImplementedError" else "error in the solution cell"
        return fail(status, f"{err['ename']}: {err['evalue']}")
    if chk is None:
        return fail("no check cell", "")
    if chk in errs:
        err = errs[chk]
        status = "not attempted" if err["ename"] in ("NotAttempted", "NotImplementedError") else "failed"
        return fail(status, f"{err['ename']}: {err['evalue']}")
    if not ran:
        return fail("not run", "the check cell did not run")
    text = "".join(o.get("text", "") for o in nb.cells[chk].get("outputs", []) if o.get("output_type") == "stream")
    return ExerciseResult(e["id"], e["title"], True, "passed", text.strip(), e["points"], e["points"])


def grade_executed(nb, notebook: str = "notebook", preset: str | None = None) -> NotebookReport:
    """Pair an executed notebook's exercise cells with their errors: the report of :func:`check_notebook`."""
    errs = cell_errors(nb)
    report = NotebookReport(notebook, preset)
    exercise_cells = set()
    for e in list_exercises(nb):
        exercise_cells.update(e[r] for r in ROLES if e[r] is not None)
        report.exercises.append(_result(e, nb, errs))
    report.other_errors = [v for k, v in sorted(errs.items()) if k not in exercise_cells]
    return report


def check_notebook(path: str | os.PathLike, timeout: int = 600, preset: str | None = None,
                   kernel_name: str | None = None, output: str | os.PathLike | None = None) -> NotebookReport:
    """Execute a (student's) whole notebook and report each exercise as passed or failed.

    ``preset`` sets ``MMN_PRESET`` for the kernel (else the environment's value, else the
    notebook's default). ``output`` saves the executed notebook.
    """
    import nbformat

    path = Path(path)
    nb = _read_notebook(path)
    env = {"MMN_PRESET": preset} if preset else {}
    t0 = time.perf_counter()
    executed = execute_notebook(nb, path.parent.resolve(), timeout, kernel_name, env)
    report = grade_executed(executed, str(path), preset or os.environ.get("MMN_PRESET"))
    report.seconds = time.perf_counter() - t0
    if output:
        with atomic_path(output) as tmp:
            nbformat.write(executed, str(tmp))
    return report


# =================================================================================== fast grading
def default_source_dir() -> Path | None:
    """The kit's own notebooks (the instructor's versions, hidden tests included), when present."""
    here = Path(__file__).resolve().parents[2] / "notebooks"
    return here if here.is_dir() else None


def exercises_notebook(submission, source):
    """A notebook of only what grading runs: for every exercise of ``source`` (in order), the
    submission's solution cell and the source's check cell; written answers are carried over from
    the submission for the gradebook. Returns ``(notebook, exercises)`` with cell indices into it
    (``solution`` None where the submission lacks the cell)."""
    import nbformat

    by_id: dict[tuple[str, str], dict] = {}
    for cell in submission.cells:
        ex, role = cell_role(cell)
        if ex is not None:
            by_id.setdefault((ex, role), cell)
    out = nbformat.v4.new_notebook()
    out.metadata = copy.deepcopy(source.metadata)
    exercises = []
    for e in list_exercises(source):
        entry = {**e, "prompt": None, "solution": None, "check": None, "answer": None}
        if e["kind"] == "manual":
            answer = by_id.get((e["id"], "answer"))
            if answer is not None:
                out.cells.append(copy.deepcopy(answer))
                entry["answer"] = len(out.cells) - 1
            exercises.append(entry)
            continue
        solution = by_id.get((e["id"], "solution"))
        if solution is not None:
            cell = copy.deepcopy(solution)
            cell.outputs, cell.execution_count = [], None
            out.cells.append(cell)
            entry["solution"] = len(out.cells) - 1
        if e["check"] is not None:
            check = copy.deepcopy(source.cells[e["check"]])
            check.outputs, check.execution_count = [], None
            out.cells.append(check)
            entry["check"] = len(out.cells) - 1
        exercises.append(entry)
    return out, exercises


def grade_notebook(path: str | os.PathLike, source: str | os.PathLike | None = None, timeout: int = 120,
                   seed: int | None = None, kernel_name: str | None = None) -> NotebookReport:
    """Grade a notebook's exercises only (fast: see the module docstring).

    Args:
        path: the submission.
        source: the instructor's notebook of the same name (its check cells, hidden tests
            included, are the ones run); default: the kit's ``notebooks/<name>`` when present,
            else the submission itself.
        timeout: seconds per cell.
        seed: ``$MMN_GRADING_SEED`` for the hidden cases (default: the environment's, else 0).
        kernel_name: the Jupyter kernel (default: the notebook's).

    Returns:
        A :class:`NotebookReport` (``mode="fast"``) with the points of every exercise.
    """
    path = Path(path)
    submission = _read_notebook(path)
    if source is None:
        d = default_source_dir()
        source = d / path.name if d is not None and (d / path.name).exists() else path
    source_nb = _read_notebook(Path(source))
    if not list_exercises(source_nb):
        raise ConfigError(f"{source}: the source notebook has no exercises to grade {path} against")
    nb, exercises = exercises_notebook(submission, source_nb)
    env = {GRADING_SEED_ENV: str(seed)} if seed is not None else {}
    t0 = time.perf_counter()
    executed = execute_notebook(nb, path.parent.resolve(), timeout, kernel_name, env) if nb.cells else nb
    errs = cell_errors(executed)
    report = NotebookReport(str(path), None, mode="fast")
    for e in exercises:
        if e["kind"] == "auto" and e["solution"] is None:
            report.exercises.append(ExerciseResult(e["id"], e["title"], False, "missing",
                                                   "the submission has no solution cell for this exercise",
                                                   0.0, e["points"]))
            continue
        report.exercises.append(_result(e, executed, errs))
    report.seconds = time.perf_counter() - t0
    return report


GRADEBOOK_COLUMNS = ("student", "notebook", "exercise", "kind", "points", "max_points", "status", "message")


def _student_of(path: Path, root: Path) -> str:
    """nbgrader's layout (``<student>/<assignment>/<notebook>``) or ``<student>/<notebook>``: the
    first folder below the root; a notebook directly in the root is its own student (its stem)."""
    rel = path.relative_to(root)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def grade_folder(folder: str | os.PathLike, source: str | os.PathLike | None = None,
                 out: str | os.PathLike | None = None, timeout: int = 120, seed: int | None = None,
                 show_progress: bool = True) -> list[dict]:
    """Grade every notebook below ``folder`` into gradebook rows (:data:`GRADEBOOK_COLUMNS`).

    Args:
        folder: the submissions (``<student>/<notebook>.ipynb``, nbgrader's
            ``submitted/<student>/<assignment>/<notebook>.ipynb`` layout, or flat files).
        source: the folder of the instructor's notebooks (default: the kit's ``notebooks/``).
        out: write the gradebook here: ``.csv`` or ``.json`` (both when the name has no suffix).
        timeout, seed: as :func:`grade_notebook`.

    Returns:
        One row per (student, notebook, exercise); written answers have empty points.
    """
    from tqdm.auto import tqdm

    root = Path(folder)
    if not root.is_dir():
        raise MissingFileError("the submissions folder does not exist", root)
    paths = sorted(p for p in root.rglob("*.ipynb") if ".ipynb_checkpoints" not in p.parts)
    if not paths:
        raise MissingFileError("no notebooks (*.ipynb) below the submissions folder", root)
    source_dir = Path(source) if source is not None else default_source_dir()
    rows = []
    for p in tqdm(paths, desc="notebooks", disable=not show_progress):
        src = source_dir / p.name if source_dir is not None else None
        if src is None or not src.exists():
            raise MissingFileError(f"no source notebook {p.name} to grade {p} against (pass --source)",
                                   src or p)
        rep = grade_notebook(p, src, timeout=timeout, seed=seed)
        for e in rep.exercises:
            rows.append({"student": _student_of(p, root), "notebook": p.name, "exercise": e.id, "kind": e.kind,
                         "points": "" if e.kind == "manual" else e.points, "max_points": e.max_points,
                         "status": e.status, "message": e.message.splitlines()[0] if e.message else ""})
    if out is not None:
        write_gradebook(rows, out)
    return rows


def write_gradebook(rows: Iterable[dict], out: str | os.PathLike) -> list[Path]:
    """Write gradebook rows as CSV and/or JSON (by the suffix of ``out``; both without one)."""
    out = Path(out)
    rows = list(rows)
    targets = [out] if out.suffix in (".csv", ".json") else [out.with_suffix(".csv"), out.with_suffix(".json")]
    for t in targets:
        t.parent.mkdir(parents=True, exist_ok=True)
        if t.suffix == ".json":
            write_json_atomic(t, rows)
        else:
            with atomic_path(t) as tmp, open(tmp, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=GRADEBOOK_COLUMNS)
                w.writeheader()
                w.writerows(rows)
    return targets
