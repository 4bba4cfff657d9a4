"""The defaults that more than one room uses, each declared once (the CLI's help, the process
entry points, the launcher and the library read them from here)."""

RECONNECT_TIMEOUT_S = 60.0  # how long every process waits for a lost router (or supervisor) [s]
STARTUP_TIMEOUT_S = 60.0  # how long the supervisor waits for every peer to appear [s]
PROGRESS_EVERY = 50  # samples between the supervisor's progress lines (fly: without a terminal)
#: the fastest flight a secure config admits unless told [samples/s] (``secure-config
#: --max-sample-hz``): a real-time flight across hosts flies 1 / dt; an unpaced one on fast
#: links as fast as its solves (2-10 ms a sample here)
MAX_SAMPLE_HZ = 250.0
