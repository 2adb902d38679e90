"""`python -m auvjax.bench`: see auvjax/bench/__init__.py."""
from auvjax.bench.cli import main

raise SystemExit(main())
