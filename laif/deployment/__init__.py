"""A cell's deployment: the host map (which service runs where, with which settings), the supervisor that
launches a host's share of it, and how a tool finds and connects to a running cell."""
