from ..utils import run_stage
from .cli import main

if __name__ == "__main__":
    raise SystemExit(run_stage(main, "exercises"))
