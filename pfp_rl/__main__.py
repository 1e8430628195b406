"""``python -m pfp_rl`` is the ``pfp-rl`` command."""
import sys

from pfp_rl.cli import main

sys.exit(main())
