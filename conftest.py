"""Repository-wide pytest setup: the test suite (and every notebook it runs) uses the tiny preset;
the suite runs in parallel processes (pytest-xdist, one per core, a test file or notebook per
process at a time), after the controller has built the shared tiny world and dataset once."""

import os
import warnings

# Notebooks read MMN_PRESET to pick their world; kernels started by nbval inherit this environment.
os.environ.setdefault("MMN_PRESET", "tiny")
os.environ.setdefault("MMN_PROGRESS", "0")
os.environ.setdefault("PYTHONHASHSEED", "0")

# Under pytest-xdist the cores are shared by the workers, and so by every notebook kernel and command
# line a worker starts: each gets its share of threads through the environment it inherits. (A
# kernel training with 2 OpenMP threads beside a busy worker on 2 cores ran 20x slower than with 1.)
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    _share = str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))
    for _name in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MMN_THREADS"):
        os.environ[_name] = _share


# A skipped test checks nothing. In CI (CI=true) every skip fails the run, with its reason, unless
# MMN_ALLOW_SKIPS=1 says that a missing optional capability is expected on that machine.
_skipped: list[str] = []


def pytest_runtest_logreport(report):
    if report.skipped and not hasattr(report, "wasxfail"):
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        _skipped.append(f"{report.nodeid}: {reason}")


def pytest_sessionfinish(session, exitstatus):
    if _skipped and os.environ.get("CI", "").lower() in ("1", "true", "yes") and \
            os.environ.get("MMN_ALLOW_SKIPS") != "1":
        print("\nCI: these tests were skipped, so the suite fails (set MMN_ALLOW_SKIPS=1 where an "
              "optional capability is missing on purpose):\n  " + "\n  ".join(_skipped))
        if session.exitstatus == 0:
            session.exitstatus = 1


def pytest_sessionstart(session):
    """Under xdist, build what every worker reads (the tiny world and its dataset) once, here in the
    controller, before the workers start: two workers must not generate the same folder."""
    config = session.config
    if hasattr(config, "workerinput") or not getattr(config.option, "numprocesses", None):
        return
    from mmn import dataset as D, world as W
    from mmn.errors import MMNWarning

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", MMNWarning)
        D.ensure_dataset(W.ensure_world("tiny", seed=0))
