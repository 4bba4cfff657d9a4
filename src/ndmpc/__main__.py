"""``python -m ndmpc``: the command line (:func:`ndmpc.cli.main`).

SIGTERM or SIGINT while the modules load (a second or more on a busy machine) ends the process
quietly, as a stop before anything was recorded: exit code 130. Each command installs its own
handlers once it has something to save.
"""

import signal
import sys


def main() -> int:
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: sys.exit(130))
    from ndmpc.cli import main as cli_main

    return cli_main()


if __name__ == "__main__":
    sys.exit(main())
