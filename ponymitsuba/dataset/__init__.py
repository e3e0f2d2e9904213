"""Rendered datasets: turntables and articulated videos with ground truth."""
