"""nbgrader itself on the kit's notebooks: ``generate_assignment`` makes the same student copies as
``python -m mmn exercises strip``, and ``autograde`` gives the solutions every auto-graded point and
a blank copy none, with the points the kit declares.

Cost: ``generate_assignment`` does not execute notebooks (seconds). ``autograde`` executes every cell
of a submission, so it grades the exercises alone (``python -m mmn exercises extract``, the
assignment a course that grades with nbgrader hands out beside the full notebooks): a kernel per
notebook and student, about a minute for the seven notebooks and two students.
"""

from __future__ import annotations

import copy
import os
import shutil
import subprocess
import sys
from pathlib import Path

import nbformat
from nbgrader.api import Gradebook

from mmn import exercises as X

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
PATHS = [p for p in sorted(NOTEBOOKS.glob("[0-9][0-9]_*.ipynb")) if X.list_exercises(nbformat.read(p, as_version=4))]


def _nbgrader(course: Path, *args: str) -> None:
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    res = subprocess.run([sys.executable, "-m", "nbgrader", *args, "--force"], cwd=course, env=env,
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "[AutogradeApp | ERROR]" not in res.stderr and "[GenerateAssignmentApp | ERROR]" not in res.stderr, res.stderr[-3000:]


def _course(tmp_path: Path) -> Path:
    course = tmp_path / "course"
    course.mkdir()
    (course / "nbgrader_config.py").write_text(
        "c = get_config()\nc.CourseDirectory.course_id = 'mmn'\n"
        f"c.CourseDirectory.root = {str(course)!r}\nc.Execute.timeout = 300\n")
    return course


def _solved_from_release(release, source):
    """A student's submission: the released copy with the solutions (and model answers) typed in."""
    solutions = {X.cell_role(c): c.source for c in source.cells if X.cell_role(c)[1] in ("solution", "answer")}
    nb = copy.deepcopy(release)
    for c in nb.cells:
        if X.cell_role(c) in solutions:
            c.source = solutions[X.cell_role(c)]
    return nb


def test_generate_assignment_and_autograde(tmp_path):
    course = _course(tmp_path)
    # 1. the whole notebooks: nbgrader's student copies are ours, cell by cell
    full = course / "source" / "notebooks"
    full.mkdir(parents=True)
    for p in PATHS:
        shutil.copy(p, full / p.name)
    _nbgrader(course, "generate_assignment", "notebooks")
    for p in PATHS:
        theirs = nbformat.read(course / "release" / "notebooks" / p.name, as_version=4)
        ours, _ = X.strip_notebook(nbformat.read(p, as_version=4), p)
        assert [c.source for c in theirs.cells] == [c.source for c in ours.cells], p.name
        assert not any(X.BEGIN_HIDDEN in c.source or "BEGIN SOLUTION" in c.source for c in theirs.cells)

    # 2. the exercises alone, autograded: a solved and a blank submission
    X.extract(PATHS, course / "source" / "exercises")
    _nbgrader(course, "generate_assignment", "exercises")
    for student in ("solved", "blank"):
        (course / "submitted" / student / "exercises").mkdir(parents=True)
    for p in PATHS:
        release = nbformat.read(course / "release" / "exercises" / p.name, as_version=4)
        source = nbformat.read(course / "source" / "exercises" / p.name, as_version=4)
        nbformat.write(release, course / "submitted" / "blank" / "exercises" / p.name)
        nbformat.write(_solved_from_release(release, source), course / "submitted" / "solved" / "exercises" / p.name)
    _nbgrader(course, "autograde", "exercises")

    declared = {p.stem: sum(e["points"] for e in X.list_exercises(nbformat.read(p, as_version=4)) if e["kind"] == "auto")
                for p in PATHS}
    written = {p.stem: sum(e["points"] for e in X.list_exercises(nbformat.read(p, as_version=4)) if e["kind"] == "manual")
               for p in PATHS}
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gb:
        solved = {nb.name: nb for nb in gb.find_submission("exercises", "solved").notebooks}
        blank = {nb.name: nb for nb in gb.find_submission("exercises", "blank").notebooks}
        assert set(solved) == set(blank) == set(declared)
        for name, points in declared.items():
            assert points > 0 and written[name] > 0
            assert solved[name].max_code_score == points and solved[name].code_score == points, name
            assert blank[name].code_score == 0, name
            assert solved[name].max_written_score == written[name]     # for a person to grade
            assert solved[name].needs_manual_grade                      # the written answers
