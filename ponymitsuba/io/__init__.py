"""File formats: images (sRGB PNG, linear EXR)."""
