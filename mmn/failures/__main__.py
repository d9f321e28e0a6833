"""``python -m mmn.failures``: the failure analysis stage (:func:`mmn.failures.cli.main`)."""

from ..utils import run_stage
from .cli import main

if __name__ == "__main__":
    raise SystemExit(run_stage(main, "failures"))
