"""``python -m minihumanoid.runtime.cli``: the console script."""

from minihumanoid.runtime.cli import main

raise SystemExit(main())
