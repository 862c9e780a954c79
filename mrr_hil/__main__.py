"""`python -m mrr_hil ...`: the `mrr-hil` command (mrr_hil.service.cli) without its console script."""
from mrr_hil.service.cli import main

raise SystemExit(main())
