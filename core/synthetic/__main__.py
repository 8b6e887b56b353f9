"""``python -m core.synthetic OUT_DIR [options]``: write a synthetic capture with ground truth."""

from .captures import main

raise SystemExit(main())
