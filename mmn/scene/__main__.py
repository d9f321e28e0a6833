"""``python -m mmn.scene``: see :func:`mmn.scene.cli.main`."""

from .cli import main

raise SystemExit(main())
