"""The agent process: one vehicle's local ND-MPC over the bus."""
