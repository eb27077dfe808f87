"""Simulators of the device links: they speak the real wire protocols on loopback or a pty."""
