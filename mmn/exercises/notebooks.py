"""The exercises' cells: nbgrader's metadata and solution markers, student copies (``strip``, as
nbgrader's ClearSolutions and ClearHiddenTests make them) and the list of a notebook's exercises."""

from __future__ import annotations

import copy
import os
import re
from pathlib import Path
from typing import Iterable

from ..errors import ConfigError, DataFormatError, MissingFileError
from ..utils import atomic_path


BEGIN_SOLUTION = "### BEGIN SOLUTION"
END_SOLUTION = "### END SOLUTION"
# nbgrader's delimiters: a line CONTAINING one of these opens or closes a region, whatever precedes it
BEGIN_DELIMITER, END_DELIMITER = "BEGIN SOLUTION", "END SOLUTION"
BEGIN_HIDDEN, END_HIDDEN = "BEGIN HIDDEN TESTS", "END HIDDEN TESTS"
#: nbgrader's default replacement of a solution region in a Python cell (ClearSolutions.code_stub).
CODE_STUB = "# YOUR CODE HERE\nraise NotImplementedError()"
#: ... and of a solution region in a Markdown cell (ClearSolutions.text_stub).
TEXT_STUB = "YOUR ANSWER HERE"
NBGRADER_SCHEMA_VERSION = 3
#: prompt (locked Markdown), solution (the student's code), check (auto-graded), answer (written,
#: graded by a person)
ROLES = ("prompt", "solution", "check", "answer")


def nbgrader_metadata(role: str, grade_id: str, points: int = 1) -> dict:
    """nbgrader cell metadata of an exercise cell (schema 3): a locked prompt, a solution cell, an
    auto-graded check cell worth ``points``, or a manually graded written answer worth ``points``."""
    if role not in ROLES:
        raise ConfigError(f"role must be one of {ROLES}, got {role!r}")
    if not re.fullmatch(r"[A-Za-z0-9_\-]+", grade_id):
        raise ConfigError(f"grade_id {grade_id!r}: use letters, digits, '-' and '_' only")
    md = {"grade": role in ("check", "answer"), "solution": role in ("solution", "answer"),
          "locked": role not in ("solution", "answer"), "schema_version": NBGRADER_SCHEMA_VERSION,
          "grade_id": grade_id, "task": False}
    if role in ("check", "answer"):
        md["points"] = points
    return md


def cell_role(cell) -> tuple[str | None, str | None]:
    """``(exercise id, role)`` of a cell from its ``mmn`` metadata, or from nbgrader's alone."""
    m = cell.get("metadata", {}).get("mmn", {})
    if m.get("exercise"):
        return m["exercise"], m.get("role")
    nb = cell.get("metadata", {}).get("nbgrader", {})
    if nb.get("solution") and nb.get("grade"):
        return nb.get("grade_id"), "answer"
    if nb.get("solution"):
        return nb.get("grade_id"), "solution"
    if nb.get("grade"):
        return nb.get("grade_id"), "check"
    return None, None


def _source(cell) -> str:
    s = cell.get("source", "")
    return "".join(s) if isinstance(s, list) else s


def replace_solution_regions(source: str, code: bool = True, where: str = "") -> tuple[str, bool]:
    """nbgrader's ClearSolutions on one cell: every region from a line containing ``BEGIN SOLUTION``
    to one containing ``END SOLUTION`` (markers included) becomes the stub, indented like the BEGIN
    line; ``BEGIN HIDDEN TESTS`` regions are removed (ClearHiddenTests). Returns the new source and
    whether anything was replaced."""
    stub = (CODE_STUB if code else TEXT_STUB).split("\n")
    out: list[str] = []
    in_solution = in_hidden = replaced = False
    for line in source.split("\n"):
        if BEGIN_DELIMITER in line:
            if in_solution:
                raise DataFormatError(f"{where}nested '{BEGIN_SOLUTION}'")
            in_solution = replaced = True
            indent = re.match(r"\s*", line).group(0)
            out.extend(indent + s for s in stub)
        elif END_DELIMITER in line:
            if not in_solution:
                raise DataFormatError(f"{where}'{END_SOLUTION}' without '{BEGIN_SOLUTION}'")
            in_solution = False
        elif BEGIN_HIDDEN in line:
            in_hidden = replaced = True
        elif END_HIDDEN in line:
            in_hidden = False
        elif not in_solution and not in_hidden:
            out.append(line)
    if in_solution:
        raise DataFormatError(f"{where}'{BEGIN_SOLUTION}' without '{END_SOLUTION}' (nbgrader treats every "
                              f"line containing '{BEGIN_DELIMITER}' as a marker)")
    if in_hidden:
        raise DataFormatError(f"{where}'{BEGIN_HIDDEN}' without '{END_HIDDEN}'")
    return "\n".join(out), replaced


def strip_notebook(nb, path: str | os.PathLike = "notebook"):
    """A student copy of a notebook (``nbformat.NotebookNode``; the input is not modified) and the
    number of cells changed. Metadata is kept (nbgrader's included); when anything was replaced,
    every output and execution count is cleared (the outputs would show the solutions' results),
    and so is the notebook's saved widget state."""
    nb = copy.deepcopy(nb)
    changed = 0
    for i, cell in enumerate(nb.cells):
        if cell.cell_type not in ("code", "markdown"):
            continue
        src = _source(cell)
        new, replaced = replace_solution_regions(src, cell.cell_type == "code", where=f"{path}: cell {i}: ")
        if replaced:
            cell.source = new
            changed += 1
    if changed:
        for cell in nb.cells:
            if cell.cell_type == "code":
                cell.outputs = []
                cell.execution_count = None
                cell.get("metadata", {}).pop("execution", None)
        nb.metadata.pop("widgets", None)      # the saved widget state of the instructor's run
    return nb, changed


def _read_notebook(path: Path):
    import nbformat

    if not path.exists():
        raise MissingFileError("notebook not found", path)
    try:
        return nbformat.read(path, as_version=4)
    except Exception as e:  # noqa: BLE001 - nbformat raises several kinds
        raise DataFormatError(f"not a readable notebook ({e})", path) from e


def _notebook_paths(items: Iterable[str | os.PathLike]) -> list[Path]:
    paths: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            paths.extend(sorted(q for q in p.glob("*.ipynb") if not q.name.startswith(".")))
        elif p.suffix == ".ipynb":
            if not p.exists():
                raise MissingFileError("notebook not found", p)
            paths.append(p)
        else:
            raise ConfigError(f"{p}: not a notebook (.ipynb) or a folder of notebooks")
    if not paths:
        raise MissingFileError("no notebooks found in " + ", ".join(map(str, items)))
    return paths


def _sources_for(notebooks, out: Path):
    """(path, notebook) of each source, once ``out`` is known not to overwrite any (and exists)."""
    paths = _notebook_paths(notebooks)
    for p in paths:
        if (out / p.name).resolve() == p.resolve():
            raise ConfigError(f"--out {out} would overwrite the source notebook {p}: choose another folder")
    out.mkdir(parents=True, exist_ok=True)
    return [(p, _read_notebook(p)) for p in paths]


def _write_notebook(nb, path: Path) -> None:
    import nbformat

    with atomic_path(path) as tmp:
        nbformat.write(nb, str(tmp))


def strip(notebooks: Iterable[str | os.PathLike], out_dir: str | os.PathLike) -> list[dict]:
    """Write student copies of notebooks (files or folders of ``*.ipynb``) into ``out_dir``.

    Notebooks without exercises are copied unchanged. Refuses to write over a source notebook.
    Returns one ``{"notebook", "output", "exercises", "cells_stripped"}`` per notebook.
    """
    out = Path(out_dir)
    rows = []
    for p, nb in _sources_for(notebooks, out):
        stripped, changed = strip_notebook(nb, p)
        _write_notebook(stripped, out / p.name)
        rows.append({"notebook": str(p), "output": str(out / p.name), "exercises": len(list_exercises(nb)),
                     "cells_stripped": changed})
    return rows


def list_exercises(nb) -> list[dict]:
    """The exercises of a notebook in order: ``{"id", "title", "prompt", "solution", "check",
    "answer", "points", "kind"}`` with cell indices (None where a role is missing); ``kind`` is
    "auto" (a solution and its check cell) or "manual" (a written answer, graded by a person)."""
    found: dict[str, dict] = {}
    for i, cell in enumerate(nb.cells):
        ex, role = cell_role(cell)
        if ex is None or role not in ROLES:
            continue
        key = ex[:-len("-check")] if role == "check" and ex.endswith("-check") and ex[:-6] in found else ex
        e = found.setdefault(key, {"id": key, "title": "", "prompt": None, "solution": None, "check": None,
                                   "answer": None, "points": 0.0, "kind": "auto"})
        e[role] = i
        if role in ("check", "answer"):
            e["points"] = float(cell.get("metadata", {}).get("nbgrader", {}).get("points", 0) or 0)
            e["kind"] = "manual" if role == "answer" else "auto"
        if role == "prompt" and not e["title"]:
            first = next((ln for ln in _source(cell).splitlines() if ln.strip()), "")
            e["title"] = first.lstrip("#").strip()
    return list(found.values())


def extract_notebook(nb):
    """A notebook of a notebook's exercises alone (prompts, solutions, checks, written questions and
    answers, in order; outputs kept), with the same metadata: an assignment that grades in seconds
    (``nbgrader autograde`` executes every cell of a submission)."""
    out = copy.deepcopy(nb)
    keep = sorted({e[r] for e in list_exercises(nb) for r in ROLES if e[r] is not None})
    out.cells = [copy.deepcopy(nb.cells[i]) for i in keep]
    return out


def extract(notebooks: Iterable[str | os.PathLike], out_dir: str | os.PathLike) -> list[dict]:
    """Write the exercises of notebooks (:func:`extract_notebook`) into ``out_dir``, one notebook
    each (notebooks without exercises are skipped). Returns ``{"notebook", "output", "exercises"}``."""
    out = Path(out_dir)
    rows = []
    for p, nb in _sources_for(notebooks, out):
        n = len(list_exercises(nb))
        if not n:
            continue
        _write_notebook(extract_notebook(nb), out / p.name)
        rows.append({"notebook": str(p), "output": str(out / p.name), "exercises": n})
    return rows
