"""`python -m auvjax.sweep`: see `auvjax.sweep`."""
from auvjax.sweep.cli import main

raise SystemExit(main())
