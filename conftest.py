"""Repository-wide pytest setup: the test suite (and every notebook it runs) uses the tiny preset."""

import os

# Notebooks read MMN_PRESET to pick their world; kernels started by nbval inherit this environment.
os.environ.setdefault("MMN_PRESET", "tiny")
os.environ.setdefault("MMN_PROGRESS", "0")
os.environ.setdefault("PYTHONHASHSEED", "0")
