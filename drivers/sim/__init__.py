"""The simulated vehicle: a virtual road, a camera that renders it, a motor controller on a pty.

Only ``drivers.factory`` builds these; the daemon sees the same interfaces as for hardware.
"""
