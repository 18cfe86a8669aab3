"""Figures and plots as PNG (OpenCV), and MP4 video."""
