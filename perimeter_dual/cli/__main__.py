"""`python -m perimeter_dual.cli`: the same as `perimeter-dual`."""

from perimeter_dual.cli import main

raise SystemExit(main())
