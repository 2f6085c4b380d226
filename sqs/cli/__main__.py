"""`python -m sqs.cli`: the `sqs` command (cluster/submit.sh runs it so on the head)."""

import sys

from sqs.cli import main

sys.exit(main())
