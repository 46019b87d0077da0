"""Simulated servo-drive firmware and joint physics for the armreg arm."""
