"""The supervisor: ground truth, the lock-step clock, the network emulator and the recording."""
