"""Exercises: strip (nbgrader's replacement), the notebooks' exercise cells, every checker and its
hidden cases (which a wrapper around the kit's implementation fails), fast grading and gradebooks,
and that stripped notebooks fail exactly their checks while everything else still runs.

Cost: the checker tests are pure Python (seconds). Fast grading runs a kernel per submission (one
notebook, three students; every notebook's solved and blank copies go through nbgrader's own
autograde in tests/test_nbgrader.py); one stripped notebook (the cheapest) runs end to end through
``check_notebook`` on the tiny preset. The other notebooks' non-exercise cells are
byte-identical to the committed ones, which nbval already executes, and a static check proves they
never read a name an exercise cell binds; ``MMN_TEST_STRIPPED=all`` executes every stripped notebook.
"""

from __future__ import annotations

import ast
import json
import os
import re
from pathlib import Path

import nbformat
import numpy as np
import pytest
import torch

from mmn import exercises as X
from mmn.exercises.keypoints import _test_cloud
from mmn import geometry, localize, mining, network, retrieval
from mmn.errors import ConfigError, DataFormatError, MissingFileError

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOK_PATHS = sorted(NOTEBOOKS.glob("[0-9][0-9]_*.ipynb"))
WITH_EXERCISES = [p for p in NOTEBOOK_PATHS if X.list_exercises(nbformat.read(p, as_version=4))]
#: executed end to end when stripped (the cheapest notebook with exercises on the tiny preset)
FULL_RUN = os.environ.get("MMN_TEST_STRIPPED", "03_mining")


def _code(src: str):
    cell = nbformat.v4.new_code_cell(src)
    return cell


def _exercise_cells(gid: str, solution: str, check: str, title: str = "Exercise"):
    cells = []
    for role, cell in (("prompt", nbformat.v4.new_markdown_cell(f"### {title}")),
                       ("solution", nbformat.v4.new_code_cell(solution)),
                       ("check", nbformat.v4.new_code_cell(check))):
        cell.metadata["nbgrader"] = X.nbgrader_metadata(role, gid if role == "solution" else f"{gid}-{role}")
        cell.metadata["mmn"] = {"exercise": gid, "role": role}
        cells.append(cell)
    return cells


# =============================================================================== strip
def test_replace_solution_regions_like_nbgrader():
    src = ("import numpy as np\n\n\ndef f(x):\n    \"\"\"doc\"\"\"\n    ### BEGIN SOLUTION\n"
           "    y = x + 1\n    return y\n    ### END SOLUTION\n\nz = 1")
    new, replaced = X.replace_solution_regions(src)
    assert replaced
    assert new == ("import numpy as np\n\n\ndef f(x):\n    \"\"\"doc\"\"\"\n    # YOUR CODE HERE\n"
                   "    raise NotImplementedError()\n\nz = 1")
    ns: dict = {}
    exec(new, ns)
    with pytest.raises(NotImplementedError):
        ns["f"](1)
    # markdown answers, hidden tests, nothing to replace
    assert X.replace_solution_regions("a\n### BEGIN SOLUTION\nsecret\n### END SOLUTION", code=False) == \
        ("a\nYOUR ANSWER HERE", True)
    assert X.replace_solution_regions("check()\n### BEGIN HIDDEN TESTS\nassert x\n### END HIDDEN TESTS") == \
        ("check()", True)
    assert X.replace_solution_regions("x = 1") == ("x = 1", False)


@pytest.mark.parametrize("bad", ["### BEGIN SOLUTION\nx", "### END SOLUTION",
                                 "### BEGIN SOLUTION\n### BEGIN SOLUTION\n### END SOLUTION"])
def test_unbalanced_markers_are_reported(bad):
    with pytest.raises(DataFormatError, match="cell 3"):
        X.replace_solution_regions(bad, where="nb.ipynb: cell 3: ")


def test_strip_notebook_keeps_metadata_and_clears_outputs():
    nb = nbformat.v4.new_notebook()
    setup = _code("print('setup')")
    setup.outputs = [nbformat.v4.new_output("stream", text="setup\n")]
    setup.execution_count = 1
    cells = _exercise_cells("ex-a", "def my_f(x):\n    ### BEGIN SOLUTION\n    return x\n    ### END SOLUTION",
                            "import mmn.exercises")
    cells[1].outputs = [nbformat.v4.new_output("stream", text="solution output\n")]
    nb.cells = [setup] + cells
    before = json.dumps(nb, sort_keys=True)
    stripped, changed = X.strip_notebook(nb)
    assert json.dumps(nb, sort_keys=True) == before              # the input is untouched
    assert changed == 1
    assert "return x" not in stripped.cells[2].source
    assert "raise NotImplementedError()" in stripped.cells[2].source
    assert all(c.get("outputs", []) == [] for c in stripped.cells if c.cell_type == "code")
    assert all(c.get("execution_count") is None for c in stripped.cells if c.cell_type == "code")
    for a, b in zip(nb.cells, stripped.cells):
        assert a.metadata["nbgrader"] == b.metadata["nbgrader"] if "nbgrader" in a.metadata else True
        assert a.metadata.get("mmn") == b.metadata.get("mmn")
        assert a.get("id") == b.get("id")
    nbformat.validate(stripped)
    again, changed_again = X.strip_notebook(stripped)           # idempotent
    assert changed_again == 0 and again == stripped
    assert X.list_exercises(stripped) == X.list_exercises(nb)


def test_strip_cli_writes_copies_and_refuses_the_source_folder(tmp_path, capsys):
    src = tmp_path / "nbs"
    src.mkdir()
    nb = nbformat.v4.new_notebook()
    nb.cells = _exercise_cells("ex-a", "def my_f():\n    ### BEGIN SOLUTION\n    return 1\n    ### END SOLUTION", "pass")
    nbformat.write(nb, src / "01_a.ipynb")
    plain = nbformat.v4.new_notebook()
    plain.cells = [_code("x = 1")]
    plain.cells[0].outputs = [nbformat.v4.new_output("stream", text="kept\n")]
    nbformat.write(plain, src / "00_b.ipynb")
    assert X.main(["strip", str(src), "--out", str(tmp_path / "student")]) == 0
    out = capsys.readouterr().out
    assert "01_a.ipynb" in out and "no exercises: copied unchanged" in out
    s = nbformat.read(tmp_path / "student" / "01_a.ipynb", as_version=4)
    assert "return 1" not in s.cells[1].source
    assert nbformat.read(tmp_path / "student" / "00_b.ipynb", as_version=4) == nbformat.read(src / "00_b.ipynb", as_version=4)
    with pytest.raises(ConfigError, match="overwrite"):
        X.strip([src], src)


# ======================================================================= the notebooks
def _strip_magics(src: str) -> str:
    return "\n".join("" if ln.lstrip().startswith(("%", "!")) else ln for ln in src.splitlines())


def _top_level_bindings(src: str) -> set[str]:
    out = set()
    for node in ast.parse(_strip_magics(src)).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            out.add(node.name)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            out.update((a.asname or a.name).split(".")[0] for a in node.names)
        else:
            out.update(n.id for n in ast.walk(node) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store))
    return out


def _names(src: str, ctx) -> set[str]:
    tree = ast.parse(_strip_magics(src))
    names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and isinstance(n.ctx, ctx)}
    if ctx is ast.Store:
        for n in ast.walk(tree):
            if isinstance(n, (ast.Import, ast.ImportFrom)):
                names.update((a.asname or a.name).split(".")[0] for a in n.names)
            elif isinstance(n, (ast.FunctionDef, ast.ClassDef)):
                names.add(n.name)
    return names


def test_some_notebooks_have_exercises():
    assert len(WITH_EXERCISES) >= 3


@pytest.mark.parametrize("path", NOTEBOOK_PATHS, ids=lambda p: p.stem)
def test_markers_only_in_solution_cells(path):
    """nbgrader refuses a solution region outside a solution cell, and treats any line containing
    the words BEGIN/END SOLUTION as a marker, prose included."""
    nb = nbformat.read(path, as_version=4)
    for i, cell in enumerate(nb.cells):
        src = cell.source
        md = cell.metadata.get("nbgrader", {})
        if X.BEGIN_DELIMITER in src or X.END_DELIMITER in src:
            assert md.get("solution"), f"cell {i} has solution markers"
        if X.BEGIN_HIDDEN in src or X.END_HIDDEN in src:      # nbgrader: hidden tests in grade cells
            assert md.get("grade") and not md.get("solution"), f"cell {i} has hidden-test markers"
    X.strip_notebook(nb, path)          # balanced everywhere


@pytest.mark.parametrize("path", WITH_EXERCISES, ids=lambda p: p.stem)
def test_exercise_cells_follow_nbgrader_conventions(path):
    """Two or three auto-graded exercises and at least one written answer per notebook, each with
    nbgrader's metadata; every check cell runs hidden cases (removed from student copies)."""
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    grade_ids = [c.metadata["nbgrader"]["grade_id"] for c in nb.cells if "nbgrader" in c.get("metadata", {})]
    assert len(grade_ids) == len(set(grade_ids)), "nbgrader grade_ids must be unique in a notebook"
    exercises = X.list_exercises(nb)
    auto = [e for e in exercises if e["kind"] == "auto"]
    manual = [e for e in exercises if e["kind"] == "manual"]
    assert 2 <= len(auto) <= 3 and len(manual) >= 1, [e["id"] for e in exercises]
    assert len({e["points"] for e in auto}) >= 1 and all(e["points"] > 0 for e in exercises)
    for e in manual:
        assert e["prompt"] is not None and e["answer"] is not None and e["prompt"] < e["answer"], e
        md = nb.cells[e["answer"]].metadata["nbgrader"]
        assert nb.cells[e["answer"]].cell_type == "markdown"
        assert md["solution"] and md["grade"] and not md["locked"] and md["points"] > 0
        assert nb.cells[e["answer"]].source.count(X.BEGIN_SOLUTION) == 1     # a model answer for graders
    for e in auto:
        assert e["prompt"] is not None and e["solution"] is not None and e["check"] is not None, e
        assert e["prompt"] < e["solution"] < e["check"], "prompt, solution, check in this order"
        for role in ("prompt", "solution", "check"):
            md = nb.cells[e[role]].metadata["nbgrader"]
            assert md["schema_version"] == 3 and re.fullmatch(r"[A-Za-z0-9_\-]+", md["grade_id"])
            assert md["solution"] == (role == "solution") and md["grade"] == (role == "check")
            assert md["locked"] == (role != "solution")
        assert nb.cells[e["check"]].metadata["nbgrader"]["points"] > 0
        sol = nb.cells[e["solution"]].source
        assert sol.count(X.BEGIN_SOLUTION) == 1 and sol.count(X.END_SOLUTION) == 1
        # a solution cell only imports and defines functions: skipping it changes nothing else
        for node in ast.parse(sol).body:
            assert isinstance(node, (ast.Import, ast.ImportFrom, ast.FunctionDef)), ast.dump(node)[:80]
        fn = [n.name for n in ast.parse(sol).body if isinstance(n, ast.FunctionDef)]
        assert len(fn) == 1 and fn[0].startswith("my_")
        check = nb.cells[e["check"]].source
        assert re.search(rf"mmn\.exercises\.check_\w+\({fn[0]}\)", check)
        hidden = check[check.index(X.BEGIN_HIDDEN):check.index(X.END_HIDDEN)]
        assert re.search(rf"mmn\.exercises\.check_\w+\({fn[0]}, hidden=True\)", hidden), check
        prompt = nb.cells[e["prompt"]].source
        assert "softplus" not in prompt                           # the task, not the formula


@pytest.mark.parametrize("path", WITH_EXERCISES, ids=lambda p: p.stem)
def test_other_cells_never_depend_on_exercise_cells(path):
    """What an exercise cell binds is either unused by the rest of the notebook or bound there too,
    so a student who skips (or breaks) an exercise still runs every other cell."""
    nb = nbformat.read(path, as_version=4)
    ex_cells = {e[r] for e in X.list_exercises(nb) for r in X.ROLES if e[r] is not None}
    code = [(i, c.source) for i, c in enumerate(nb.cells) if c.cell_type == "code"]
    bound_by_exercises = set().union(*(_top_level_bindings(s) for i, s in code if i in ex_cells))
    others = [s for i, s in code if i not in ex_cells]
    read_elsewhere = set().union(*(_names(s, ast.Load) for s in others))
    bound_elsewhere = set().union(*(_names(s, ast.Store) for s in others))
    leaking = (bound_by_exercises & read_elsewhere) - bound_elsewhere
    assert not leaking, f"cells outside the exercises read {sorted(leaking)}, which only exercise cells define"
    assert not any(n.startswith("my_") for n in bound_by_exercises & read_elsewhere)


@pytest.mark.parametrize("path", WITH_EXERCISES, ids=lambda p: p.stem)
def test_committed_solutions_pass_their_checks(path, capsys):
    """Each committed solution, run on its own (no kernel), passes its checker."""
    nb = nbformat.read(path, as_version=4)
    for e in (e for e in X.list_exercises(nb) if e["kind"] == "auto"):
        ns: dict = {}
        exec(nb.cells[e["solution"]].source, ns)
        exec(nb.cells[e["check"]].source, ns)                   # the visible and the hidden cases
        out = capsys.readouterr().out
        assert out.count("✓ passed") == 2 and "hidden cases" in out
        stripped, _ = X.replace_solution_regions(nb.cells[e["solution"]].source)
        ns = {}
        exec(stripped, ns)
        with pytest.raises(X.NotAttempted, match="NotImplementedError"):
            exec(nb.cells[e["check"]].source, ns)


@pytest.mark.slow
@pytest.mark.parametrize("path", [p for p in WITH_EXERCISES if FULL_RUN == "all" or p.stem == FULL_RUN],
                         ids=lambda p: p.stem)
def test_stripped_notebook_runs_except_its_exercises(path, tmp_path):
    """A whole stripped notebook, executed once (tiny preset, errors recorded per cell): exactly its
    check cells fail, with NotImplementedError; every other cell runs."""
    X.strip([path], tmp_path)
    rep = X.check_notebook(tmp_path / path.name, timeout=600)
    assert rep.other_errors == [], rep.format()
    auto = [e for e in X.list_exercises(nbformat.read(path, as_version=4)) if e["kind"] == "auto"]
    assert [e.status for e in rep.exercises if e.kind == "auto"] == ["not attempted"] * len(auto)


def test_check_cli_reports_each_exercise(tmp_path, capsys):
    nb = nbformat.v4.new_notebook()
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    se3 = ("import numpy as np\nfrom mmn.geometry import rotation_from_rpy\n\n\ndef my_se3_from_xyzrpy(v):\n"
           "    ### BEGIN SOLUTION\n    T = np.eye(4)\n    T[:3, :3] = rotation_from_rpy(np.asarray(v[3:])){}\n"
           "    T[:3, 3] = v[:3]\n    return T\n    ### END SOLUTION")
    check = "import mmn.exercises\nmmn.exercises.check_se3_from_xyzrpy(my_se3_from_xyzrpy)"
    nb.cells = ([_code("import os\nprint(os.environ.get('MMN_PRESET'))")]
                + _exercise_cells("ex-good", se3.format(""), check, "good")
                + _exercise_cells("ex-wrong", se3.format(".T").replace("my_se3", "my_se3b"), check.replace("my_se3", "my_se3b"), "wrong")
                + _exercise_cells("ex-todo", X.replace_solution_regions(se3.format(""))[0].replace("my_se3", "my_se3c"),
                                  check.replace("my_se3", "my_se3c"), "todo")
                + [_code("after = 1 + 1")])
    path = tmp_path / "nb.ipynb"
    nbformat.write(nb, path)
    rc = X.main(["check", str(path), "--full", "--timeout", "120", "--json", str(tmp_path / "r.json"),
                 "--output", str(tmp_path / "done.ipynb")])
    out = capsys.readouterr().out
    assert rc == 1
    report = json.loads((tmp_path / "r.json").read_text())[0]
    status = {e["id"]: e["status"] for e in report["exercises"]}
    assert status == {"ex-good": "passed", "ex-wrong": "failed", "ex-todo": "not attempted"}
    wrong = next(e for e in report["exercises"] if e["id"] == "ex-wrong")["message"]
    assert "expected" in wrong and "got" in wrong and "transpose" in wrong
    assert report["other_errors"] == [] and "every other cell ran" in out
    done = nbformat.read(tmp_path / "done.ipynb", as_version=4)
    assert done.cells[-1].execution_count is not None              # ran after the failures
    # only the good exercise: exit code 0
    nb.cells = nb.cells[:4]
    nbformat.write(nb, path)
    assert X.main(["check", str(path), "--full", "--preset", "tiny"]) == 0
    assert "1 of 1 exercises passed" in capsys.readouterr().out
    with pytest.raises(ConfigError, match="--full"):
        X.main(["check", str(path), "--output", str(tmp_path / "x.ipynb")])


# ============================================================================ the checkers
def _fails(checker, fn, *fragments):
    with pytest.raises(X.ExerciseFailed) as info:
        checker(fn)
    msg = str(info.value)
    for f in fragments:
        assert f in msg, msg
    return msg


def test_checkers_name_input_expected_and_got():
    msg = _fails(X.check_se3_from_xyzrpy, lambda v: np.eye(4), "expected", "got", "input", "case")
    assert "mmn.geometry.se3_from_xyzrpy" in msg


def test_checker_reports_not_attempted_errors_and_wrong_types():
    def todo(*a, **k):
        raise NotImplementedError()

    def broken(v):
        return undefined_name  # noqa: F821

    with pytest.raises(X.NotAttempted):
        X.check_recall_at_k(todo)
    _fails(X.check_se3_from_xyzrpy, broken, "NameError", "input")
    _fails(X.check_pose_errors, lambda a, b: 1.0, "tuple")
    _fails(X.check_se3_from_xyzrpy, lambda v: np.eye(3), "shape")
    assert issubclass(X.ExerciseFailed, AssertionError)


def test_se3_checker(capsys):
    X.check_se3_from_xyzrpy(lambda v: geometry.se3_from_xyzrpy(v))
    assert "✓ passed" in capsys.readouterr().out

    def wrong_order(v):
        Rx, Ry, Rz = (geometry.rotation_from_rpy(a) for a in ([v[3], 0, 0], [0, v[4], 0], [0, 0, v[5]]))
        return geometry.make_se3(Rx @ Ry @ Rz, v[:3])
    _fails(X.check_se3_from_xyzrpy, wrong_order, "Rz(yaw) @ Ry(pitch) @ Rx(roll)")
    _fails(X.check_se3_from_xyzrpy, lambda v: geometry.make_se3(geometry.rotation_from_rpy(v[3:]), [0, 0, 0]),
           "translation only", "last column")


def test_project_checker(capsys):
    from mmn.robotcar import CameraModel

    def right(p, K, size):
        return CameraModel("m", K[0, 0], K[1, 1], K[0, 2], K[1, 2]).project(p, size)
    X.check_project_points(right)
    assert "✓ passed" in capsys.readouterr().out

    def image_frame_confusion(p, K, size):
        uv, depth, vis = right(p, K, size)
        uv = np.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]], 1)
        return uv, depth, vis
    _fails(X.check_project_points, image_frame_confusion, "CAMERA frame")

    def strict_border(p, K, size):
        uv, depth, vis = right(p, K, size)
        return uv, depth, vis & (uv[:, 0] < size[1] - 0.5)
    _fails(X.check_project_points, strict_border, "visible", "image border")


def test_submap_checker(capsys):
    from mmn.lidar_map import cut_submaps
    from mmn.robotcar import InsTable

    def right(xyz, length, min_last):
        ts = np.arange(len(xyz), dtype=np.int64) * 1000
        ids = np.full(len(xyz), -1)
        for k, (a, b, _) in enumerate(cut_submaps(InsTable(None, ts, np.c_[xyz, np.zeros_like(xyz)]),
                                                  0, int(ts[-1]), length, min_last)):
            ids[(ts >= a) & (ts < b)] = k
        return ids
    X.check_submap_ids(right)
    assert "✓ passed" in capsys.readouterr().out

    def keep_tail(xyz, length, min_last):
        return np.floor(np.r_[0, np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))] / length)
    _fails(X.check_submap_ids, keep_tail, "min_last_m")

    def crow_flies(xyz, length, min_last):
        return np.floor(np.linalg.norm(xyz - xyz[0], axis=1) / length)
    _fails(X.check_submap_ids, crow_flies, "expected")


def test_iss_reference_matches_open3d():
    """The checkers' ISS reference gives open3d's keypoints, up to exact ties of l3 between
    neighbours (identical neighbourhoods), which open3d breaks by rounding."""
    from scipy.spatial import cKDTree

    from mmn.keypoints import IssConfig, iss_keypoints

    for seed, r_sal, r_nm in ((0, 0.5, 0.3), (2, 1.0, 0.5)):
        pts = _test_cloud(seed, 600)
        l3 = X.iss_third_eigenvalues(pts, r_sal)
        mine = X.iss_non_max(pts, l3, r_nm)
        kp = iss_keypoints(pts, IssConfig(salient_radius=r_sal, non_max_radius=r_nm))
        theirs = np.zeros(len(pts), bool)
        theirs[kp.index] = True
        assert theirs.sum() >= 10
        nbrs = cKDTree(pts).query_ball_point(pts, r_nm)
        for i in np.flatnonzero(mine != theirs):
            others = [j for j in nbrs[i] if j != i]
            assert mine[i] and np.isclose(l3[others], l3[i], rtol=1e-9, atol=0).any(), i


def test_iss_checkers(capsys):
    X.check_iss_saliency(lambda p, r, g21, g32, mn: X.iss_third_eigenvalues(p, r, g21, g32, mn))
    X.check_iss_non_max(lambda p, l3, r, mn: X.iss_non_max(p, l3, r, mn))
    assert capsys.readouterr().out.count("✓ passed") == 2

    def scatter(p, r, g21, g32, mn):
        from scipy.spatial import cKDTree

        n = np.asarray(cKDTree(p).query_ball_point(p, r, return_length=True))
        return X.iss_third_eigenvalues(p, r, g21, g32, mn) * n
    _fails(X.check_iss_saliency, scatter, "divide it by the number of neighbours")
    _fails(X.check_iss_non_max, lambda p, l3, r, mn: X.iss_non_max(p, np.where(l3 > 0, l3, 1e-12), r, mn) | (l3 <= 0),
           "not salient")


def test_mining_checkers(capsys):
    def right(proj, sift, radius, min_views):
        F, M = proj.shape[:2]
        match = np.full((F, M), -1)
        for f in range(F):
            ok = np.isfinite(proj[f, :, 0])
            match[f, ok] = mining.nearest_within(proj[f, ok], sift[f], radius)[0]
        return match, (match >= 0).sum(0) >= min_views
    X.check_match_tracks(right)
    X.check_greedy_suppression(lambda p, pr, r: mining.greedy_suppression(p, pr, r))
    assert capsys.readouterr().out.count("✓ passed") == 2

    def no_radius(proj, sift, radius, min_views):
        return right(proj, sift, 1e9, min_views)
    _fails(X.check_match_tracks, no_radius, "within radius_px")

    def local_maxima(p, pr, r):
        d = np.linalg.norm(p[:, None] - p[None], axis=2)
        np.fill_diagonal(d, np.inf)
        return np.array([all(pr[i] >= pr[j] for j in np.flatnonzero(d[i] <= r)) for i in range(len(p))])
    _fails(X.check_greedy_suppression, local_maxima, "sequential")


def test_loss_checker(capsys):
    X.check_soft_margin_triplet_loss(lambda p, a, b, alpha=5.0: network.triplet_loss(p, a, b, alpha)[0])
    assert "✓ passed" in capsys.readouterr().out

    def squared(p, a, b, alpha=5.0):
        return torch.nn.functional.softplus(alpha * (((p - a) ** 2).sum(1) - ((p - b) ** 2).sum(1))).mean()

    def naive(p, a, b, alpha=5.0):
        d = torch.linalg.norm(p - a, dim=1) - torch.linalg.norm(p - b, dim=1)
        return torch.log(1 + torch.exp(alpha * d)).mean()

    def summed(p, a, b, alpha=5.0):
        return network.soft_margin_triplet_loss(network.euclidean_distance(p, a), network.euclidean_distance(p, b), alpha) * len(p)

    def detached(p, a, b, alpha=5.0):
        return torch.tensor(float(network.triplet_loss(p, a, b, alpha)[0]))
    _fails(X.check_soft_margin_triplet_loss, squared, "not its square")
    _fails(X.check_soft_margin_triplet_loss, naive, "softplus")
    _fails(X.check_soft_margin_triplet_loss, summed, "mean")
    _fails(X.check_soft_margin_triplet_loss, detached, "gradient")


def test_recall_checker(capsys):
    X.check_recall_at_k(lambda q, d, t, ks: retrieval.recall_at_k(q, d, t, ks))
    assert "✓ passed" in capsys.readouterr().out

    def farthest(q, d, t, ks):
        order = np.argsort(-retrieval.pairwise_sq_distances(q, d), axis=1)
        return {k: float(np.mean([t[i] in order[i, :k] for i in range(len(t))])) for k in ks}

    def counts(q, d, t, ks):
        return {k: v * len(q) for k, v in retrieval.recall_at_k(q, d, t, ks).items()}
    _fails(X.check_recall_at_k, farthest, "FARTHEST")
    _fails(X.check_recall_at_k, counts, "share")
    _fails(X.check_recall_at_k, lambda q, d, t, ks: [0.5] * len(ks), "dict")


def test_pose_error_checker(capsys):
    X.check_pose_errors(lambda a, b: (localize.translation_error(a, b), localize.rotation_error_deg(a, b)))
    assert "✓ passed" in capsys.readouterr().out

    def unclipped(a, b):
        return (localize.translation_error(a, b),
                np.degrees(np.arccos((np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2)))

    def radians(a, b):
        return localize.translation_error(a, b), np.radians(localize.rotation_error_deg(a, b))
    msg = _fails(X.check_pose_errors, unclipped, "expected")
    assert "clip" in msg or "arccos" in msg
    _fails(X.check_pose_errors, radians, "degrees")


def test_precision_by_class_checker(capsys):
    X.check_precision_by_class(X.precision_by_class)
    assert "✓ passed" in capsys.readouterr().out

    def over_all(ids, ok):
        from mmn.classes import NAMES, UNKNOWN

        return {("unknown" if c == UNKNOWN else NAMES[c]): float(np.mean((ids == c) & ok)) for c in np.unique(ids)}
    _fails(X.check_precision_by_class, over_all, "OF THAT CLASS")
    _fails(X.check_precision_by_class, lambda ids, ok: {int(c): 1.0 for c in np.unique(ids)}, "classes present")


def test_every_checker_is_listed():
    assert all(callable(c) and c.__name__ == f"check_{k}" for k, c in X.CHECKERS.items())
    assert len(X.CHECKERS) == 16


# ====================================================================== hidden cases and grading
def _reference_wrappers():
    """For every checker, a student's function that only calls the kit's own implementation."""
    from mmn.lidar_map import cut_submaps
    from mmn.robotcar import CameraModel, InsTable

    def submap_ids(xyz, length, min_last):
        ts = np.arange(len(xyz), dtype=np.int64) * 20000 + 1_400_000_000_000_000
        ins = InsTable(None, ts, np.c_[xyz, np.zeros((len(xyz), 3))])
        ids = np.full(len(xyz), -1)
        for k, (t0, t1, _) in enumerate(cut_submaps(ins, int(ts[0]), int(ts[-1]), length, min_last)):
            ids[(ts >= t0) & (ts < t1)] = k
        return ids

    def project(p, K, size):
        return CameraModel("w", K[0, 0], K[1, 1], K[0, 2], K[1, 2]).project(p, size)

    def match_tracks(proj, sift, radius, min_views):
        F, M = proj.shape[:2]
        match = np.full((F, M), -1)
        for f in range(F):
            ok = np.isfinite(proj[f, :, 0])
            match[f, ok] = mining.nearest_within(proj[f, ok], sift[f], radius)[0]
        fr, kp = np.nonzero(match >= 0)
        return match, mining.count_views(kp, fr, M) >= min_views

    return {
        "se3_from_xyzrpy": geometry.se3_from_xyzrpy, "project_points": project, "submap_ids": submap_ids,
        "iss_saliency": X.iss_third_eigenvalues, "iss_non_max": X.iss_non_max, "match_tracks": match_tracks,
        "greedy_suppression": mining.greedy_suppression,
        "soft_margin_triplet_loss": lambda p, a, b, alpha=5.0: network.triplet_loss(p, a, b, alpha)[0],
        "pointnet_global_feature": X.pointnet_global_feature, "recall_at_k": retrieval.recall_at_k,
        "chance_recall": retrieval.chance_recall_at_k,
        "pose_errors": lambda a, b: (localize.translation_error(a, b), localize.rotation_error_deg(a, b)),
        "ransac_iterations": localize.ransac_iterations_needed,
        "inliers": lambda T, uv, xyz, K, thr: localize.reprojection_residuals(T, uv, xyz, K) <= thr,
        "precision_by_class": X.precision_by_class, "min_inlier_share": X.min_inlier_share,
    }


@pytest.mark.parametrize("name", sorted(X.CHECKERS))
def test_a_wrapper_of_the_kits_function_passes_the_visible_cases_and_fails_the_hidden_ones(name, capsys):
    """The notebook's visible check cannot tell a wrapper around the kit's implementation from a
    real answer; the hidden cases (with the kit's functions disabled) can, and the kit's functions
    work again afterwards."""
    check, wrapper = X.CHECKERS[name], _reference_wrappers()[name]
    check(wrapper)
    assert "✓ passed" in capsys.readouterr().out
    with pytest.raises(X.ReferenceCalled, match="write it yourself"):
        check(wrapper, hidden=True)
    check(wrapper)                                               # restored
    assert "✓ passed" in capsys.readouterr().out


def test_hidden_cases_follow_the_grading_seed(monkeypatch, capsys):
    """The hidden cases are drawn from $MMN_GRADING_SEED: the same seed gives the same cases, another
    seed others, and a right answer passes them all; a bad seed is a clear error."""
    seen = []

    def recording(x):
        seen.append(np.asarray(x).copy())
        return geometry.se3_from_xyzrpy(np.asarray(x))

    def right(x):
        x = np.asarray(x, float)
        T = np.eye(4)
        T[:3, :3] = geometry.rotation_from_axis_angle([0, 0, x[5]]) @ \
            geometry.rotation_from_axis_angle([0, x[4], 0]) @ geometry.rotation_from_axis_angle([x[3], 0, 0])
        T[:3, 3] = x[:3]
        return T

    def cases(seed):
        seen.clear()
        monkeypatch.setenv(X.GRADING_SEED_ENV, str(seed))
        X.check_se3_from_xyzrpy(recording)                   # the visible run never changes
        visible = [s.copy() for s in seen]
        X.check_se3_from_xyzrpy(right, hidden=True)
        seen.clear()
        with pytest.raises(X.ReferenceCalled):
            X.check_se3_from_xyzrpy(recording, hidden=True)
        return visible
    assert all(np.array_equal(a, b) for a, b in zip(cases(1), cases(2)))
    for seed in (3, 4):
        X.check_se3_from_xyzrpy(right, hidden=True)
    monkeypatch.setenv(X.GRADING_SEED_ENV, "7")
    rng_a = X.case_rng(6)
    assert X.case_rng(6).random() == rng_a.random()           # outside a hidden run: the visible stream
    monkeypatch.setenv(X.GRADING_SEED_ENV, "seven")
    with pytest.raises(X.ExerciseFailed, match=X.GRADING_SEED_ENV):
        X.check_se3_from_xyzrpy(right, hidden=True)
    capsys.readouterr()


def test_hidden_random_cases_differ_with_the_seed(monkeypatch):
    """The random cases of a hidden run are the grading seed's, not the notebook's."""
    inputs = {}
    for seed in ("1", "2"):
        monkeypatch.setenv(X.GRADING_SEED_ENV, seed)
        got = []

        def spy(w, s, c):
            got.append((w, s, c))
            return localize.ransac_iterations_needed(w, s, c)
        with pytest.raises(X.ReferenceCalled):
            X.check_ransac_iterations(lambda w, s, c: spy(w, s, c), hidden=True)
        got.clear()
        X.check_ransac_iterations(lambda w, s, c: (got.append((w, s, c)), _iterations(w, s, c))[1], hidden=True)
        inputs[seed] = got
    visible = []
    X.check_ransac_iterations(lambda w, s, c: (visible.append((w, s, c)), _iterations(w, s, c))[1])
    assert inputs["1"] != inputs["2"] and inputs["1"] != visible
    assert inputs["1"][:5] == visible[:5]                     # the named cases are the same


def _iterations(w, s, c):
    p = w ** s
    return float("inf") if p == 0 else 1.0 if p == 1 else np.log(1 - c) / np.log1p(-p)


def test_new_checkers_name_the_common_mistakes(capsys):
    # PointNet: mean instead of max, no batch axis
    def mean_pool(x, W1, b1, W2, b2):
        return np.maximum(np.maximum(x @ W1 + b1, 0) @ W2 + b2, 0).mean(axis=1)
    _fails(X.check_pointnet_global_feature, mean_pool, "MAXIMUM")

    def pooled_over_batch(x, W1, b1, W2, b2):
        return np.maximum(np.maximum(x @ W1 + b1, 0) @ W2 + b2, 0).max(axis=0)
    _fails(X.check_pointnet_global_feature, pooled_over_batch, "axis 1")
    # chance recall: k over the mean size; no cap at 1
    _fails(X.check_chance_recall, lambda m, ks: {k: float(k / np.mean(m)) for k in ks}, "per-query")
    # RANSAC iterations: w instead of w**s; rounding up accepted
    _fails(X.check_ransac_iterations,
           lambda w, s, c: float("inf") if w == 0 else 1.0 if w == 1 else np.log(1 - c) / np.log(1 - w), "w ** sample_size")
    X.check_ransac_iterations(lambda w, s, c: float(np.ceil(_iterations(w, s, c))))
    assert "✓ passed" in capsys.readouterr().out
    # inliers: the inverse pose; points behind the camera
    def inverted(T, uv, xyz, K, thr):
        return localize.reprojection_residuals(np.linalg.inv(T), uv, xyz, K) <= thr
    _fails(X.check_inliers, inverted, "do not invert")

    def no_depth_test(T, uv, xyz, K, thr):
        q = xyz @ T[:3, :3].T + T[:3, 3]
        return np.linalg.norm(q[:, :2] / q[:, 2:3] * K[0, 0] + K[:2, 2] - uv, axis=1) <= thr
    _fails(X.check_inliers, no_depth_test, "behind the camera")
    # the smallest inlier share: the sample share instead of the point share
    _fails(X.check_min_inlier_share, lambda n, s, c: 1 - (1 - c) ** (1 / n), "w ** sample_size")


def test_fast_grading_of_a_class_into_a_gradebook(tmp_path, capsys):
    """``exercises grade``: a solved, a blank and a wrapping submission of two notebooks, graded from
    their exercise cells against the kit's check cells (hidden cases included, as nbgrader restores
    them); the gradebook has one row per student, notebook and exercise."""
    import csv

    names = ["05_retrieval.ipynb"]             # every notebook: tests/test_nbgrader.py (nbgrader's autograde)
    subs = tmp_path / "submitted"
    for student in ("ann", "bob", "cy"):
        (subs / student / "week5").mkdir(parents=True)
    X.strip([NOTEBOOKS / n for n in names], subs / "bob" / "week5")
    for n in names:
        nb = nbformat.read(NOTEBOOKS / n, as_version=4)
        nbformat.write(nb, subs / "ann" / "week5" / n)
        # cy wraps the kit's recall@K and edits the check cells away
        cy = nb
        for c in cy.cells:
            if c.metadata.get("mmn") == {"exercise": "ex05-recall", "role": "solution"}:
                c.source = ("from mmn.retrieval import recall_at_k\n\n\ndef my_recall_at_k(query, database, true_index, ks=(1, 5)):\n"
                            "    return recall_at_k(query, database, true_index, ks)")
            if c.metadata.get("mmn", {}).get("role") == "check":
                c.source = "pass"
        nbformat.write(cy, subs / "cy" / "week5" / n)
    assert X.main(["grade", str(subs), "--out", str(tmp_path / "book"), "--no-progress"]) == 0
    out = capsys.readouterr().out
    rows = list(csv.DictReader(open(tmp_path / "book.csv")))
    assert json.loads((tmp_path / "book.json").read_text()) == [
        {**r, "points": (float(r["points"]) if r["points"] != "" else ""), "max_points": float(r["max_points"])} for r in rows]
    assert set(rows[0]) == set(X.GRADEBOOK_COLUMNS)
    auto = {(r["student"], r["exercise"]): r for r in rows if r["kind"] == "auto"}
    expected = [e for n in names for e in X.list_exercises(nbformat.read(NOTEBOOKS / n, as_version=4))]
    assert len(rows) == 3 * len(expected)
    for e in (e for e in expected if e["kind"] == "auto"):
        assert float(auto[("ann", e["id"])]["points"]) == e["points"] > 0
        assert float(auto[("bob", e["id"])]["points"]) == 0 and auto[("bob", e["id"])]["status"] == "not attempted"
    assert auto[("cy", "ex05-recall")]["status"] == "failed" and "yourself" in auto[("cy", "ex05-recall")]["message"]
    assert float(auto[("cy", "ex05-chance")]["points"]) == 1        # the kit's check cell ran, not cy's
    manual = [r for r in rows if r["kind"] == "manual"]
    assert manual and all(r["points"] == "" and r["status"] == "manual" for r in manual)
    assert "ann:" in out and "bob: 0 of" in out

    # one notebook, fast: the stripped copy fails (exit 1), each exercise 'not attempted'
    rc = X.main(["check", str(subs / "bob" / "week5" / names[0]), "--json", str(tmp_path / "r.json")])
    assert rc == 1
    rep = json.loads((tmp_path / "r.json").read_text())[0]
    assert rep["mode"] == "fast" and rep["points"] == 0 and rep["max_points"] > 0
    with pytest.raises(MissingFileError, match="does not exist"):
        X.grade_folder(tmp_path / "nothing")


@pytest.mark.parametrize("path", NOTEBOOK_PATHS, ids=lambda p: p.stem)
def test_no_saved_widget_state_is_committed(path):
    """A widget's saved state is the instructor's last session (hundreds of KB, stale on first
    open): committed notebooks carry none, and student copies drop it too."""
    nb = nbformat.read(path, as_version=4)
    assert "widgets" not in nb.metadata
    nb.metadata["widgets"] = {"application/vnd.jupyter.widget-state+json": {"state": {}}}
    if X.list_exercises(nb):
        assert "widgets" not in X.strip_notebook(nb, path)[0].metadata


@pytest.mark.parametrize("path", NOTEBOOK_PATHS, ids=lambda p: p.stem)
def test_every_cell_with_outputs_has_run(path):
    """nbval refuses a cell that has outputs but no execution count ("unrun reference cell")."""
    nb = nbformat.read(path, as_version=4)
    unrun = [i for i, c in enumerate(nb.cells) if c.cell_type == "code" and c.outputs and c.execution_count is None]
    assert not unrun, f"cells {unrun} have outputs but no execution count"
