"""``python -m mmn.world``: the world stage, as ``python -m mmn world`` runs it."""

from ..utils import run_stage
from .cli import main

if __name__ == "__main__":
    raise SystemExit(run_stage(main, "world"))
