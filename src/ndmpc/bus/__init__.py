"""The bus: key expressions, wire messages and Zenoh session set-up (the only zenoh user)."""
