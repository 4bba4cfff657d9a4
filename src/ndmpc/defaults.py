"""The defaults that more than one room uses, each declared once (the CLI's help, the process
entry points, the launcher and the library read them from here)."""

RECONNECT_TIMEOUT_S = 60.0  # how long every process waits for a lost router (or supervisor) [s]
STARTUP_TIMEOUT_S = 60.0  # how long the supervisor waits for every peer to appear [s]
PROGRESS_EVERY = 50  # samples between the supervisor's progress lines (fly: without a terminal)
#: the fastest flight a secure config admits unless told [samples/s] (``secure-config
#: --max-sample-hz``): a real-time flight across hosts flies 1 / dt; an unpaced one as fast as
#: its solves, under 2 ms a sample for the pair on CI's machine, where 250 dropped V0's states
MAX_SAMPLE_HZ = 2000.0
