"""Exercises for the notebooks: checkers, student copies (strip) and grading (check, grade).

Every numbered notebook holds two or three auto-graded exercises and a written question, in cells
that follow nbgrader's conventions, so instructors who use nbgrader can import the notebooks
unchanged:

1. a Markdown **prompt** (nbgrader: read-only, locked) stating the task;
2. a **solution** cell defining a function ``my_<something>``, the solution between the lines
   ``### BEGIN SOLUTION`` and ``### END SOLUTION`` (nbgrader metadata ``"solution": true``);
3. a **check** cell (nbgrader: ``"grade": true``, locked, worth the exercise's points) calling a
   checker, e.g. ``mmn.exercises.check_se3_from_xyzrpy(my_se3_from_xyzrpy)``, and, inside
   ``### BEGIN HIDDEN TESTS`` / ``### END HIDDEN TESTS`` (removed from student copies), the same
   checker with ``hidden=True``: cases drawn from ``$MMN_GRADING_SEED`` while the kit's own
   implementation is disabled (:mod:`~mmn.exercises.base`);
4. a **written answer** (nbgrader: a manually graded Markdown answer with points): a question the
   notebook's results raise, answered in words and graded by a person.

A checker runs the student's function on several cases and compares it with the kit's own
implementation (or the ground truth it stands for): on a mismatch it raises :class:`ExerciseFailed`
(an ``AssertionError``) saying which input, what was expected, what came out and, where a common
mistake is recognised, a hint; on success it prints ``✓ passed: ...``. A function that still raises
``NotImplementedError`` gives :class:`NotAttempted`.

Exercises are self-contained: the rest of each notebook keeps using ``mmn``'s implementation, the
names an exercise defines (``my_*``) are used nowhere else, and a solution cell imports what it
uses, so a student who skips one still runs the whole notebook and grading needs only the
exercise cells. The cells carry ``"mmn": {"exercise": <grade_id>, "role": "prompt" | "solution" |
"check" | "answer"}`` metadata beside nbgrader's. :func:`strip` reproduces nbgrader's ClearSolutions
and ClearHiddenTests.

Submodules: :mod:`~mmn.exercises.base` (exception types, messages, hidden cases), the checkers of
each notebook (:mod:`~mmn.exercises.lidar_map` 01, :mod:`~mmn.exercises.keypoints` 02,
:mod:`~mmn.exercises.mining` 03, :mod:`~mmn.exercises.network` 04, :mod:`~mmn.exercises.retrieval`
05, :mod:`~mmn.exercises.localization` 06, :mod:`~mmn.exercises.failures` 07),
:mod:`~mmn.exercises.notebooks` (cells, metadata, student copies), :mod:`~mmn.exercises.grading`
(fast and whole-notebook grading, gradebooks) and :mod:`~mmn.exercises.cli`.

Command line (``python -m mmn exercises ...``)::

    strip notebooks --out DIR       student copies: each solution becomes ``raise NotImplementedError()``
                                    (nbgrader's replacement), hidden tests removed, outputs cleared
    extract notebooks --out DIR     the exercises alone: an assignment that grades in seconds
    check NOTEBOOK [--full]         grade a notebook: its exercises only, against the kit's check
                                    cells (seconds); --full executes every cell (``MMN_PRESET``)
    grade SUBMISSIONS --out BOOK    grade a folder of students' notebooks into a CSV/JSON gradebook
    list NOTEBOOK...                the exercises of notebooks, their kind and points
"""

from .base import (case_rng, checker, ExerciseFailed, GRADING_SEED_ENV, grading_seed, NotAttempted,
                   ReferenceCalled, references_disabled)
from .lidar_map import check_project_points, check_se3_from_xyzrpy, check_submap_ids
from .keypoints import check_iss_non_max, check_iss_saliency, iss_non_max, iss_third_eigenvalues
from .mining import check_greedy_suppression, check_match_tracks
from .network import check_pointnet_global_feature, check_soft_margin_triplet_loss, pointnet_global_feature
from .retrieval import check_chance_recall, check_recall_at_k
from .localization import check_inliers, check_pose_errors, check_ransac_iterations
from .failures import check_min_inlier_share, check_precision_by_class, min_inlier_share, precision_by_class
from .notebooks import (BEGIN_DELIMITER, BEGIN_HIDDEN, BEGIN_SOLUTION, cell_role, CODE_STUB, END_DELIMITER,
                        END_HIDDEN, END_SOLUTION, extract, extract_notebook,
                        list_exercises, nbgrader_metadata, replace_solution_regions, ROLES, strip,
                        strip_notebook, TEXT_STUB)
from .grading import (cell_errors, check_notebook, execute_notebook, exercises_notebook, ExerciseResult,
                      grade_executed, grade_folder,
                      grade_notebook, GRADEBOOK_COLUMNS, NotebookReport, write_gradebook)
from .cli import main

#: the checkers by the name of the function they check (``my_<name>`` in the notebooks)
CHECKERS = {
    "se3_from_xyzrpy": check_se3_from_xyzrpy, "project_points": check_project_points,
    "submap_ids": check_submap_ids, "iss_saliency": check_iss_saliency, "iss_non_max": check_iss_non_max,
    "match_tracks": check_match_tracks, "greedy_suppression": check_greedy_suppression,
    "soft_margin_triplet_loss": check_soft_margin_triplet_loss,
    "pointnet_global_feature": check_pointnet_global_feature, "recall_at_k": check_recall_at_k,
    "chance_recall": check_chance_recall, "pose_errors": check_pose_errors,
    "ransac_iterations": check_ransac_iterations, "inliers": check_inliers,
    "precision_by_class": check_precision_by_class, "min_inlier_share": check_min_inlier_share,
}

__all__ = [
    "ExerciseFailed", "NotAttempted", "ReferenceCalled", "GRADING_SEED_ENV", "grading_seed", "case_rng",
    "checker", "references_disabled",
    *[f.__name__ for f in CHECKERS.values()],
    "iss_third_eigenvalues", "iss_non_max", "pointnet_global_feature", "precision_by_class", "min_inlier_share",
    "BEGIN_SOLUTION", "END_SOLUTION", "BEGIN_DELIMITER", "END_DELIMITER", "BEGIN_HIDDEN", "END_HIDDEN",
    "CODE_STUB", "TEXT_STUB", "ROLES",
    "nbgrader_metadata", "cell_role", "replace_solution_regions", "strip_notebook", "strip", "list_exercises",
    "extract_notebook", "extract",
    "ExerciseResult", "NotebookReport", "check_notebook", "execute_notebook", "cell_errors", "grade_executed",
    "exercises_notebook",
    "grade_notebook", "grade_folder", "write_gradebook", "GRADEBOOK_COLUMNS", "CHECKERS", "main",
]
