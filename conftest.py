"""Repository-wide pytest setup: the test suite (and every notebook it runs) uses the tiny preset."""

import os

# Notebooks read MMN_PRESET to pick their world; kernels started by nbval inherit this environment.
os.environ.setdefault("MMN_PRESET", "tiny")
os.environ.setdefault("MMN_PROGRESS", "0")
os.environ.setdefault("PYTHONHASHSEED", "0")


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
