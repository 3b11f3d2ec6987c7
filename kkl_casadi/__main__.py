"""``python -m kkl_casadi ...`` is the ``kkl-casadi`` command."""

from .job.cli import main

raise SystemExit(main())
