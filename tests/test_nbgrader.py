"""nbgrader itself on the kit's notebooks: ``generate_assignment`` makes the same student copies as
``python -m mmn exercises strip``, and ``autograde`` gives the solutions every auto-graded point and
a blank copy none, with the points the kit declares.

Cost: ``generate_assignment`` does not execute notebooks (seconds). ``autograde`` executes every cell
of a submission, so it grades the exercises alone (``python -m mmn exercises extract``, the
assignment a course that grades with nbgrader hands out beside the full notebooks), all seven
notebooks' exercises in one notebook: one kernel per student.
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

    # 2. the exercises alone, autograded: a solved and a blank submission. The seven notebooks'
    # exercises go into one notebook (their grade_ids are unique across notebooks), so autograde
    # starts one kernel per student instead of seven.
    X.extract(PATHS, tmp_path / "extracted")
    combined = nbformat.read(tmp_path / "extracted" / PATHS[0].name, as_version=4)
    combined.cells = [c for p in PATHS for c in nbformat.read(tmp_path / "extracted" / p.name, as_version=4).cells]
    (course / "source" / "exercises").mkdir(parents=True)
    nbformat.write(combined, course / "source" / "exercises" / "exercises.ipynb")
    _nbgrader(course, "generate_assignment", "exercises")
    for student in ("solved", "blank"):
        (course / "submitted" / student / "exercises").mkdir(parents=True)
    release = nbformat.read(course / "release" / "exercises" / "exercises.ipynb", as_version=4)
    nbformat.write(release, course / "submitted" / "blank" / "exercises" / "exercises.ipynb")
    nbformat.write(_solved_from_release(release, combined), course / "submitted" / "solved" / "exercises" / "exercises.ipynb")
    _nbgrader(course, "autograde", "exercises")

    exercises = [e for p in PATHS for e in X.list_exercises(nbformat.read(p, as_version=4))]
    auto = {e["id"]: e["points"] for e in exercises if e["kind"] == "auto"}
    written = {e["id"]: e["points"] for e in exercises if e["kind"] == "manual"}
    assert len(auto) >= 2 * len(PATHS) and len(written) >= len(PATHS)
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gb:
        solved = gb.find_submission_notebook("exercises", "exercises", "solved")
        blank = gb.find_submission_notebook("exercises", "exercises", "blank")
        assert solved.max_code_score == sum(auto.values()) == solved.code_score
        assert blank.code_score == 0
        assert solved.max_written_score == sum(written.values()) and solved.needs_manual_grade
        for grade_id, points in auto.items():                   # every check cell, one by one
            s_grade = gb.find_grade(f"{grade_id}-check", "exercises", "exercises", "solved")
            b_grade = gb.find_grade(f"{grade_id}-check", "exercises", "exercises", "blank")
            assert s_grade.max_score == points == s_grade.score and b_grade.score == 0, grade_id
