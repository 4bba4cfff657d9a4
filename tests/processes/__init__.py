"""Tests that run the real processes: routers, agents, leader and supervisor as OS processes."""
