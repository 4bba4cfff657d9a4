"""The virtual leader V0: its reference trajectory and (in :mod:`ndmpc.leader.process`) its process."""

from ndmpc.leader.reference import reference_inputs, reference_trajectory

__all__ = ["reference_inputs", "reference_trajectory"]
