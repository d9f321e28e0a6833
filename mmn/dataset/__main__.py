"""``python -m mmn.dataset``: the dataset stage (:func:`mmn.dataset.cli.main`)."""

from ..utils import run_stage
from .cli import main

if __name__ == "__main__":
    raise SystemExit(run_stage(main, "dataset"))
