import sys

from ndmpc.cli import main

sys.exit(main())
