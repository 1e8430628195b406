"""One mapping from errors to exit codes for every ``pfp-rl`` sub-command.

Bad input (a ``ValueError``, a missing file, an unreadable checkpoint) and a full disk print
``pfp-rl <command>: error: <message>`` and exit with 2, with no traceback; a training run that
diverged prints its message and exits with 3. Anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import errno
import sys
from typing import Callable

BAD_INPUT = 2
DIVERGED = 3


def run_reporting_errors(command: str, run: Callable[[], int | None]) -> int:
    """``run()``'s exit code (None -> 0), or the code of a known error, reported on stderr."""
    from pfp_rl.training.checkpoint import CheckpointError
    from pfp_rl.training.loop import TrainingDiverged

    try:
        return int(run() or 0)
    except TrainingDiverged as err:
        print(f"pfp-rl {command}: training diverged: {err}", file=sys.stderr)
        return DIVERGED
    except (ValueError, FileNotFoundError, CheckpointError) as err:
        print(f"pfp-rl {command}: error: {err}", file=sys.stderr)
        return BAD_INPUT
    except OSError as err:
        if err.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        print(f"pfp-rl {command}: error: the disk is full ({err}). Free some space and run the same command "
              "again: `collect` keeps every finished episode and continues after them, `train --resume` continues "
              "from the last checkpoint.", file=sys.stderr)
        return BAD_INPUT
